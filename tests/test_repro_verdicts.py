"""The reproduction's interval rule (issue 33), tested before the run it judges: paired bootstrap
over test samples and seeds, Holm across a claim's comparisons, three verdicts."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.reproduce.verdicts import bootstrap_diff, holm, interval_verdicts, two_sided_p


def test_holm_matches_the_hand_computed_step_down():
    # sorted p: 0.01 (x3 = 0.03), 0.02 (x2 = 0.04), 0.04 (x1 = 0.04, kept monotone)
    assert holm([0.04, 0.01, 0.02]) == pytest.approx([0.04, 0.03, 0.04])
    assert holm([0.5, 0.6]) == pytest.approx([1.0, 1.0])  # capped at 1


def test_the_bootstrap_pairs_the_samples_across_arms():
    # the samples vary a lot, the arms differ by a constant 0.02 on every sample: paired, the
    # difference is exact; unpaired resampling would spread it by the samples' variance
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 1, 400)
    a, b = np.stack([base + 0.02] * 3), np.stack([base] * 3)
    d = bootstrap_diff(a, b, n_boot=300)
    assert d.mean() == pytest.approx(0.02) and d.std() < 1e-9


def test_seeds_of_each_arm_are_resampled_on_their_own():
    b = np.zeros((3, 50))
    a = np.stack([np.full(50, 0.3), np.zeros(50), np.zeros(50)])  # one lucky seed of three
    d = bootstrap_diff(a, b, n_boot=500)
    assert d.mean() == pytest.approx(0.1, abs=0.02) and d.std() > 0.05
    assert two_sided_p(d) > 0.05  # one seed is not evidence


def test_three_verdicts_and_holm_over_the_comparisons():
    rng = np.random.default_rng(1)
    base = rng.uniform(0.2, 0.6, 300)

    def arm(shift, noise=0.01):
        return np.stack([base + shift + rng.normal(0, noise, 300) for _ in range(5)])

    cur = arm(0.05)
    out = interval_verdicts(
        {
            "vs random": (cur, arm(0.0)),  # clearly ahead
            "vs hard-only": (cur, arm(0.10)),  # clearly behind
            "vs full": (cur, arm(0.05)),  # the same
        }
    )
    assert out["vs random"]["verdict"] == "agrees" and out["vs random"]["ci"][0] > 0
    assert out["vs hard-only"]["verdict"] == "does not reproduce" and out["vs hard-only"]["ci"][1] < 0
    assert out["vs full"]["verdict"] == "within noise"
    assert out["vs full"]["ci"][0] < 0 < out["vs full"]["ci"][1]
    for v in out.values():
        assert v["ci"][0] <= v["diff"] <= v["ci"][1] and 0 < v["p_holm"] <= 1


def test_holm_can_turn_a_lone_significant_comparison_into_noise():
    # the smallest shift that is significant alone (p just under 0.05) is within noise among six
    # comparisons: Holm multiplies the smallest p by 6
    rng = np.random.default_rng(2)
    base = rng.uniform(0.2, 0.6, 200)
    noise = [rng.normal(0, 0.05, 200) for _ in range(10)]
    cur = np.stack([base + e for e in noise[:5]])
    other = np.stack([base + e for e in noise[5:]])
    shift = next(
        x for x in np.arange(0.0, 0.05, 0.0005) if two_sided_p(bootstrap_diff(cur + x, other)) < 0.05
    )
    pairs = {"edge": (cur + shift, other)} | {f"null{i}": (cur, other) for i in range(5)}
    out = interval_verdicts(pairs)
    raw = [two_sided_p(bootstrap_diff(a, b)) for a, b in pairs.values()]
    assert [v["p_holm"] for v in out.values()] == pytest.approx(holm(raw))
    assert raw[0] < 0.05 and out["edge"]["verdict"] == "within noise"


def test_arms_must_share_their_samples():
    with pytest.raises(ValueError, match="same samples"):
        bootstrap_diff(np.zeros((2, 5)), np.zeros((2, 6)))


def _eval_file(path, ious, extra=()):
    """An evaluation's per-sample file as train eval writes it: driving test samples, then others."""
    samples = [
        {
            "sample_id": f"s{i:03d}",
            "dataset": "coda" if i % 2 else "bdd100k",
            "split": "test",
            "task": "ground",
        }
        | {"iou": float(v), "ok": True}
        for i, v in enumerate(ious)
    ]
    samples += [
        {"sample_id": f"r{i}", "dataset": "refcoco", "split": "val", "task": "rec", "iou": v, "ok": True}
        for i, v in enumerate(extra)
    ]
    import json

    path.write_text(json.dumps({"samples": samples[::-1]}))  # stored order is not the arms' order
    return str(path)


def test_the_report_judges_claims_a_and_b_by_the_interval_rule(tmp_path):
    """From the runs' evaluation files to the verdicts: curriculum clearly above SFT agrees, a random
    arm with the same scores is within noise, a better easy-only arm does not reproduce; RefCOCO
    samples are not counted."""
    from pipelines.reproduce.metrics import arm_scores
    from pipelines.reproduce.verdicts import claim_intervals

    rng = np.random.default_rng(1)
    base = rng.uniform(0.1, 0.6, 300)
    arms = {"curriculum": 0.08, "sft": 0.0, "random": 0.08, "easy-only": 0.2}
    results = {}
    for meth, lift in arms.items():
        for seed in (0, 1, 2):
            noise = rng.normal(0, 0.01, base.size)
            path = _eval_file(tmp_path / f"{meth}-{seed}.json", base + lift + noise, extra=[1.0] * 20)
            results[f"{meth}-s{seed}"] = {"job": {"name": f"{meth}-s{seed}"}, "evals": {"test": path}}
    results["hard-only-s0"] = {"error": "RuntimeError: boom"}
    scores = arm_scores(results, ("curriculum", "sft", "random", "easy-only", "hard-only"))
    assert set(scores) == {"curriculum", "sft", "random", "easy-only"} and scores["sft"].shape == (3, 300)
    iv = claim_intervals(scores)
    assert iv["a"]["sft"]["verdict"] == "agrees" and iv["a"]["sft"]["ci"][0] > 0.05
    assert iv["b"]["random"]["verdict"] == "within noise"
    assert iv["b"]["easy-only"]["verdict"] == "does not reproduce"
    assert "hard-only" not in iv["b"]


def test_the_gradient_variance_is_judged_by_the_same_rule_with_steps_paired(tmp_path):
    """Claim (b)'s policy-gradient variance (issue 33 item 4): lower with the curriculum than with
    random mixing agrees, equal to full within noise, higher does not reproduce; a run without the
    metric, or with another number of measured steps, leaves its arm out."""
    from pipelines.reproduce.metrics import grad_var_series
    from pipelines.reproduce.verdicts import claim_intervals

    rng = np.random.default_rng(3)
    trend = np.linspace(2.0, 1.0, 40)  # the schedule's shape, shared by every arm (it cancels)

    def run(name, level, n=40):
        rel = trend[:n] * level + rng.normal(0, 0.05, n)
        metrics = [{"step": i + 1, "grad_var_rel": float(v), "grad_var_n": 8} for i, v in enumerate(rel)]
        metrics.insert(3, {"step": 0, "grad_var_rel": None})  # an unmeasured step is skipped
        return name, {"job": {"name": name, "kind": "grpo"}, "metrics": metrics}

    results = dict(
        [run(f"curriculum-s{s}", 1.0) for s in range(3)]
        + [run(f"random-s{s}", 1.3) for s in range(3)]
        + [run(f"full-s{s}", 1.0) for s in range(3)]
        + [run(f"easy-only-s{s}", 0.5) for s in range(2)]
        + [run("easy-only-s2", 0.5, n=30)]  # another length: the arm cannot be paired by step
    )
    series = grad_var_series(results, ("curriculum", "random", "full", "easy-only"))
    assert set(series) == {"curriculum", "random", "full"} and series["random"].shape == (3, 40)
    iv = claim_intervals({}, series)["grad_var"]
    assert iv["random"]["verdict"] == "agrees" and iv["random"]["ci"][0] > 0  # random - curriculum
    assert iv["full"]["verdict"] == "within noise"
    worse = claim_intervals({}, {"curriculum": series["random"], "random": series["curriculum"]})["grad_var"]
    assert worse["random"]["verdict"] == "does not reproduce"
