"""Does a gate arm learn its train prompts or the task (pipelines/reproduce/fit.py): its rule,
tested before the run it judges. The whole command runs in the quick gate's test
(tests/test_gate.py), on the quick gate's work folder."""

from __future__ import annotations

import math

import numpy as np
import pytest
import typer

from pipelines.reproduce import fit, gate


def _runs(rng, start, gain, noise, seeds=3):
    return np.stack([start + gain + rng.normal(0, noise, start.size) for _ in range(seeds)])


def test_an_arm_that_gains_on_its_prompts_only_learns_them_beyond_the_task():
    rng = np.random.default_rng(0)
    train, val = rng.uniform(0, 0.6, 800), rng.uniform(0, 0.6, 300)
    v = fit.verdict(train, _runs(rng, train, 0.15, 0.02), val, _runs(rng, val, 0.04, 0.02))
    assert v["train_gain"] == pytest.approx(0.15, abs=0.01) and v["val_gain"] == pytest.approx(0.04, abs=0.01)
    assert v["gap"] == pytest.approx(v["train_gain"] - v["val_gain"])
    assert v["learns_prompts_beyond_task"] and v["gap"] > 3 * v["gap_se"] and v["seeds"] == 3


def test_an_arm_that_gains_as_much_on_new_samples_does_not():
    rng = np.random.default_rng(1)
    train, val = rng.uniform(0, 0.6, 800), rng.uniform(0, 0.6, 300)
    # the seeds differ by a point or so on both sides, as the gate's runs do
    by_seed = [0.035, 0.045, 0.055]
    runs_train = np.stack([train + g + rng.normal(0, 0.05, 800) for g in by_seed])
    runs_val = np.stack([val + g - 0.003 + rng.normal(0, 0.05, 300) for g in by_seed])
    v = fit.verdict(train, runs_train, val, runs_val)
    assert not v["learns_prompts_beyond_task"] and abs(v["gap"]) < 0.01


def test_the_gaps_se_counts_both_sides_and_the_seeds():
    rng = np.random.default_rng(2)
    train, val = np.zeros(400), np.zeros(100)
    # a 6-point gap from seeds that disagree on train: not a gap the rule takes
    noisy = np.stack([np.full(400, 0.30), np.full(400, 0.0), np.full(400, 0.0)])
    v = fit.verdict(train, noisy, val, _runs(rng, val, 0.04, 0.01))
    assert v["gap"] == pytest.approx(0.06, abs=0.005)
    assert v["gap_se"] == pytest.approx(math.hypot(v["train_se"], v["val_se"]))
    assert v["train_se"] > 0.05 and not v["learns_prompts_beyond_task"]


def test_arm_runs_are_the_gates_own_run_names():
    record = {
        "budget": {"lr": 5e-5, "temperature": 0.7, "beta": 0.04, "sft_lr": 1e-4, "sft_coord_sigma": 15.0}
    }
    arms = fit.arm_runs(record, [4, 5])
    knobs = {"lr": 5e-5, "temperature": 0.7, "beta": 0.04}
    assert arms["grpo"] == [gate.grpo_job(knobs, seed).name for seed in (4, 5)]
    sft = {"sft_lr": 1e-4, "sft_coord_sigma": 15.0}
    assert arms["sft"] == [gate.sft_job(sft, seed).name for seed in (4, 5)]
    plain = fit.arm_runs({"budget": record["budget"] | {"sft_coord_sigma": 0.0}}, [4])["sft"]
    assert plain == [gate.sft_job({"sft_lr": 1e-4}, 4).name]  # plain SFT keeps its old names


def test_pool_curve_reads_the_gain_per_doubling_and_the_pool_the_bar_needs():
    points = [{"n_train": n, "val_gain": g} for n, g in ((500, 0.02), (1000, 0.03), (2000, 0.04))]
    c = fit.pool_curve(points)
    assert c["gain_per_doubling"] == pytest.approx(0.01)
    assert c["pool_for_min_gain"] == pytest.approx(4000) and c["extrapolated"]
    inside = fit.pool_curve([{"n_train": n, "val_gain": g} for n, g in ((500, 0.04), (1000, 0.06))])
    assert inside["pool_for_min_gain"] == pytest.approx(707.1, abs=0.1) and not inside["extrapolated"]
    flat = fit.pool_curve([{"n_train": n, "val_gain": g} for n, g in ((500, 0.04), (1000, 0.035))])
    assert flat["pool_for_min_gain"] is None and not flat["extrapolated"]


def test_pools_are_fractions_of_the_pool_in_one_line_else():
    assert fit.fraction_list(None) == () and fit.fraction_list("0.5, 0.25,0.5") == (0.25, 0.5)
    for bad in ("0.5,x", "1", "0", "", "0.5,1.5"):
        with pytest.raises(typer.BadParameter):
            fit.fraction_list(bad)
