"""Does a gate arm learn its train prompts or the task (pipelines/reproduce/fit.py): its rule,
tested before the run it judges. The whole command runs in the quick gate's test
(tests/test_gate.py), on the quick gate's work folder."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
import typer

from pipelines.reproduce import data as repro_data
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


def test_pools_are_shares_of_the_pool_or_larger_pools_in_one_line_else():
    assert fit.fraction_list(None) == () and fit.fraction_list("0.5, 0.25,0.5") == (0.25, 0.5)
    assert fit.fraction_list("4,0.25,2") == (0.25, 2.0, 4.0)
    for bad in ("0.5,x", "1", "0", "", "0.5,1", "-2"):
        with pytest.raises(typer.BadParameter):
            fit.fraction_list(bad)


# the line of the pool's own points: +2 points per doubling, +4 at 1,000 samples
LINE = fit.pool_curve([{"n_train": n, "val_gain": g} for n, g in ((250, 0.0), (500, 0.02), (1000, 0.04))])


def test_a_larger_pool_on_the_line_within_two_se_and_its_bar():
    b = fit.beyond(LINE, {"n_train": 2000, "val_gain": 0.05, "se": 0.006})
    assert b["predicted"] == pytest.approx(0.06) and b["off_line"] == pytest.approx(-0.01)
    assert b["line"] == "on" and b["reaches_bar"]  # 1.7 SE off the line; 5 points, > 3 SE
    assert not fit.beyond(LINE, {"n_train": 2000, "val_gain": 0.05, "se": 0.02})["reaches_bar"]  # 2.5 SE


def test_a_larger_pool_that_gains_less_than_the_line_says_is_below_it():
    b = fit.beyond(LINE, {"n_train": 4000, "val_gain": 0.045, "se": 0.01})  # the line says 8
    assert b["line"] == "below" and b["off_line"] == pytest.approx(-0.035)
    assert b["reaches_bar"] is False  # 4.5 points: short of the bar, though on the bar's side of 3 SE
    assert fit.beyond(LINE, {"n_train": 2000, "val_gain": 0.09, "se": 0.01})["line"] == "above"


def test_a_larger_benchmark_whose_val_samples_differ_is_refused(tmp_path):
    rows = {
        "dataset": ["coda", "coda", "bdd100k", "refcoco"],
        "split": ["train", "val", "train", "val"],
        "bbox": [[1.0, 2, 3, 4], [5.0, 6, 7, 8], [0.0, 0, 9, 9], [2.0, 2, 4, 4]],
    }
    gate_latent, larger = tmp_path / "gate.parquet", tmp_path / "larger.parquet"
    pl.DataFrame(rows).write_parquet(gate_latent)
    more = pl.DataFrame(rows).vstack(pl.DataFrame({k: v[:1] for k, v in rows.items()}))
    more.with_row_index().with_columns(
        bbox=pl.when(pl.col("index") == 0).then([9.0, 9, 9, 9]).otherwise(pl.col("bbox"))
    ).drop("index").write_parquet(larger)
    fit.same_held_out(gate_latent, larger)  # other train samples, the same val samples: taken
    moved = pl.DataFrame(rows).with_columns(split=pl.Series(["train", "val", "train", "test"]))
    moved.write_parquet(larger)
    with pytest.raises(repro_data.BenchmarkError, match="not those of"):
        fit.same_held_out(gate_latent, larger)
