"""Compute to reach (pipelines/reproduce/reach.py): the steps each arm needs to reach the same val mIoU."""

from __future__ import annotations

import pytest

from pipelines.reproduce import reach


def test_steps_to_reach_interpolates_between_kept_points():
    curve = [[0, 0.30], [450, 0.33], [600, 0.36]]
    assert reach.steps_to_reach(curve, 0.30) == 0.0  # the start already there
    assert reach.steps_to_reach(curve, 0.315) == pytest.approx(225.0)
    assert reach.steps_to_reach(curve, 0.345) == pytest.approx(525.0)
    assert reach.steps_to_reach(curve, 0.36) == pytest.approx(600.0)
    assert reach.steps_to_reach(curve, 0.37) is None  # never
    # the first crossing counts, not a later one after a dip
    assert reach.steps_to_reach([[0, 0.3], [450, 0.34], [600, 0.31]], 0.32) == pytest.approx(225.0)


def test_the_target_is_the_lowest_final_mean_and_every_arm_reaches_it():
    curves = {
        "curriculum": {0: [[0, 0.30], [450, 0.34], [600, 0.35]], 1: [[0, 0.30], [450, 0.32], [600, 0.33]]},
        "random": {0: [[0, 0.30], [450, 0.31], [600, 0.32]], 1: [[0, 0.30], [450, 0.32], [600, 0.32]]},
    }
    r = reach.reach(curves, prompts=8, group=8)
    assert r["target_val_driving_miou"] == pytest.approx(0.32)  # random's final mean
    cur, rnd = r["arms"]["curriculum"], r["arms"]["random"]
    assert rnd["steps"] == pytest.approx(600.0)  # the arm at the target reaches it at its end
    assert cur["steps"] == pytest.approx(300.0)  # mean curve 0.30 -> 0.33 at 450: 0.32 at 2/3 of the way
    assert cur["interpolated_from_start"] and not rnd["interpolated_from_start"]
    assert cur["prompt_visits"] == pytest.approx(300.0 * 8) and cur["answers"] == pytest.approx(300.0 * 64)
    assert cur["per_seed"] == {"0": pytest.approx(225.0), "1": pytest.approx(450.0)}
    assert cur["seeds_reaching"] == 2 and cur["per_seed_sd"] > 0
    assert rnd["per_seed"]["0"] == pytest.approx(600.0) and rnd["per_seed"]["1"] == pytest.approx(450.0)


def test_an_arm_below_the_target_on_every_seed_never_reaches_it():
    curves = {"a": {0: [[0, 0.3], [600, 0.4]]}, "b": {0: [[0, 0.3], [600, 0.35]]}}
    r = reach.reach(curves, prompts=4, group=8)
    assert r["arms"]["b"]["steps"] == pytest.approx(600.0)
    assert r["arms"]["a"]["steps"] == pytest.approx(300.0)
    lonely = reach.reach({"a": {0: [[0, 0.3], [600, 0.2]]}, "b": {0: [[0, 0.3], [600, 0.25]]}}, 4, 8)
    assert lonely["arms"]["a"]["steps"] == 0.0  # both end below the start: reached at the start


def test_a_work_folder_without_settings_is_one_line(tmp_path, capsys):
    assert reach.main(["--work", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "no reproduction settings" in capsys.readouterr().err
