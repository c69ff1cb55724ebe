"""The gate of "training that teaches" (pipelines/reproduce/gate.py): its rule, tested before the run it judges."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipelines.reproduce import gate


def test_gain_is_the_mean_paired_difference():
    start = np.array([0.0, 0.0])
    runs = np.array([[0.1, 0.3], [0.2, 0.0]])
    g, se = gate.paired_gain(start, runs, n_boot=200)
    assert g == pytest.approx(0.15)
    assert se > 0


def test_a_large_consistent_gain_passes():
    rng = np.random.default_rng(0)
    start = rng.uniform(0, 0.6, 300)
    runs = np.stack([start + 0.08 + rng.normal(0, 0.02, 300) for _ in range(3)])
    v = gate.verdict(start, runs)
    assert v["passed"] and v["gain"] == pytest.approx(0.08, abs=0.01) and v["gain"] > 3 * v["se"]


def test_a_consistent_gain_below_five_points_fails():
    rng = np.random.default_rng(1)
    start = rng.uniform(0, 0.6, 300)
    runs = np.stack([start + 0.03 + rng.normal(0, 0.01, 300) for _ in range(3)])
    v = gate.verdict(start, runs)
    assert not v["passed"] and v["gain"] > 3 * v["se"]


def test_a_large_but_noisy_gain_fails():
    rng = np.random.default_rng(2)
    start = rng.uniform(0, 0.6, 20)
    # one seed far ahead, two behind: the mean gain is 6 points, the seeds disagree
    runs = np.stack([start + 0.5, start - 0.16, start - 0.16])
    v = gate.verdict(start, runs)
    assert v["gain"] == pytest.approx(0.06)
    assert not v["passed"] and v["gain"] < 3 * v["se"]


def test_seed_noise_counts_not_only_the_samples():
    start = np.zeros(500)
    same = np.stack([np.full(500, 0.06)] * 3)
    split = np.stack([np.full(500, 0.16), np.full(500, 0.01), np.full(500, 0.01)])
    assert gate.paired_gain(start, same)[1] == pytest.approx(0.0)
    assert gate.paired_gain(start, split)[1] > 0.02


def test_runs_must_cover_the_starts_samples():
    with pytest.raises(ValueError, match="seeds"):
        gate.paired_gain(np.zeros(3), np.zeros((2, 4)))


def test_selection_never_uses_a_gate_seed():
    assert gate.SELECTION_SEED not in gate.GATE_SEEDS and gate.GATE.seeds == gate.GATE_SEEDS
    names = {gate.grpo_job(k, gate.SELECTION_SEED).name for k in gate.CANDIDATES}
    assert len(names) == len(gate.CANDIDATES)  # every candidate runs under its own name


@pytest.mark.slow
def test_quick_gate_writes_the_record_the_issue_names(tmp_path):
    rc = gate.main(["--quick", "--work", str(tmp_path / "w"), "--out", str(tmp_path / "out"), "--jobs", "1"])
    assert rc == 0
    rec = json.loads((tmp_path / "out" / "gate.json").read_text())
    for key in (
        "start_val_driving_miou",
        "grpo_val_driving_miou",
        "sft_val_driving_miou",
        "grpo_se",
        "sft_se",
    ):
        assert 0.0 <= rec[key] <= 1.0
    assert len(rec["model"]) == 64
    assert {"steps", "prompts_per_step", "lr", "temperature", "beta"} <= set(rec["budget"])
    assert len(rec["selection"]["grpo"]) == 2 and "passed" in rec
    md = (tmp_path / "out" / "gate.md").read_text()
    assert "grounding checkpoint (start)" in md and "gate: GRPO random" in md
