"""The reproduction's verdicts: the rules, fixed before the runs they judge, and their application
to the numbers ``pipelines.reproduce.metrics`` collects. Tested in tests/test_repro_verdicts.py.

Two rules:

- **The interval rule** (issue 33; claim (a)'s driving mIoU, every comparison of claim (b), the
  online arm, claim (b)'s policy-gradient variance): the difference, its 95% percentile interval
  from a paired bootstrap over test samples and seeds (``bootstrap_diff``), the two-sided p-value
  Holm-adjusted across a claim's comparisons; "agrees" when it rejects 0 on the paper's side, "does
  not reproduce" on the other, else "within noise" (``interval_verdicts``).
- **The seed-spread rule** (``verdict``; the rest): one named score per verdict; the gap between
  the two sides counts only beyond the seed spread (the pooled standard deviation over seeds of
  claim (b)'s methods on driving test mIoU, ``metrics.seed_spread``): "agrees" when the paper's side
  leads by more than it, "does not reproduce" when it trails by more, else "within noise". The
  sweeps run one seed, so they are judged against the same spread.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from pipelines.reproduce.metrics import CLAIM_B, mean_std, method_table, scorer_rows, seed_spread


def verdict(
    better: float | None, worse: float | None, spread: float | None, words=("agrees", "does not reproduce")
) -> str:
    """The one rule every verdict uses: ``better - worse`` against ``spread`` (module docstring)."""
    if better is None or worse is None:
        return "not measured"
    gap, noise = better - worse, spread or 0.0
    if gap > noise:
        return words[0]
    if -gap > noise:
        return words[1]
    return "within noise"


N_BOOT = 2000


LEVEL = 0.95


def bootstrap_diff(a, b, n_boot: int = N_BOOT, seed: int = 0) -> np.ndarray:
    """[n_boot] draws of mean(a) - mean(b), ``a`` [Sa, n] and ``b`` [Sb, n] (or [n]: one run) the
    per-sample scores of two arms' seeds on the same n samples. Each draw resamples the samples
    once for both arms (paired: a sample's difficulty cancels) and each arm's seeds on their own
    (the seeds of two arms are not paired), so the draws spread by both noises."""
    a, b = np.atleast_2d(np.asarray(a, dtype=float)), np.atleast_2d(np.asarray(b, dtype=float))
    if a.shape[1] != b.shape[1] or a.shape[1] == 0:
        raise ValueError(f"both arms need scores on the same samples, got {a.shape} and {b.shape}")
    rng = np.random.default_rng(seed)
    n = a.shape[1]
    out = np.empty(n_boot)
    for i in range(n_boot):
        cols = rng.integers(0, n, n)
        ra = rng.integers(0, a.shape[0], a.shape[0])
        rb = rng.integers(0, b.shape[0], b.shape[0])
        out[i] = a[np.ix_(ra, cols)].mean() - b[np.ix_(rb, cols)].mean()
    return out


def two_sided_p(draws: np.ndarray) -> float:
    """The bootstrap's two-sided p-value for a difference of 0: twice the smaller tail, at most 1
    (with the draws' +1 correction, never exactly 0)."""
    n = len(draws)
    below = (np.sum(draws <= 0) + 1) / (n + 1)
    above = (np.sum(draws >= 0) + 1) / (n + 1)
    return float(min(1.0, 2 * min(below, above)))


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (the family-wise error rate over the comparisons)."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        out[i] = running
    return out


def interval_verdicts(
    pairs: dict[str, tuple[Any, Any]], level: float = LEVEL, words=("agrees", "does not reproduce")
) -> dict[str, dict[str, Any]]:
    """For each comparison {name: (paper's side, other side)} of one claim: the difference, its
    ``level`` percentile interval, the Holm-adjusted p-value over the claim's comparisons, and the
    verdict: ``words[0]`` when the adjusted test rejects 0 on the paper's side, ``words[1]`` when
    on the other side, else "within noise"."""
    draws = {k: bootstrap_diff(a, b) for k, (a, b) in pairs.items()}
    names = list(draws)
    adjusted = holm([two_sided_p(draws[k]) for k in names])
    alpha = 1 - level
    out = {}
    for k, p_adj in zip(names, adjusted, strict=True):
        d = draws[k]
        a, b = pairs[k]
        diff = float(np.mean(a) - np.mean(b))
        lo, hi = (float(x) for x in np.quantile(d, [alpha / 2, 1 - alpha / 2]))
        word = "within noise" if p_adj >= alpha else (words[0] if diff > 0 else words[1])
        out[k] = {"diff": diff, "ci": [lo, hi], "p_holm": p_adj, "verdict": word}
    return out


GRAD_VAR_BASELINES = ("random", "full")  # the paper: lower policy-gradient variance than these


def claim_intervals(
    scores: dict[str, np.ndarray], grad_var: dict[str, np.ndarray] | None = None
) -> dict[str, Any]:
    """The pre-registered interval verdicts (``interval_verdicts``) on driving test mIoU: claim (a)
    curriculum GRPO vs SFT, claim (b) the curriculum vs each of ``CLAIM_B`` (Holm over (b)'s), and
    the online curriculum vs the offline one and random mixing (its own Holm family). With
    ``grad_var`` (``grad_var_series``), claim (b)'s policy-gradient variance by the same rule, the
    measured steps in the role of the test samples (paired by step index, so the lr schedule and
    the stage cancel; the seeds resampled on their own), lower being the paper's side: ``diff`` is
    the baseline's mean minus the curriculum's (Holm over ``GRAD_VAR_BASELINES``)."""
    have = [m for m in CLAIM_B if m in scores]
    out: dict[str, Any] = {"a": {}, "b": {}, "grad_var": {}}
    gv = grad_var or {}
    base = [m for m in GRAD_VAR_BASELINES if m in gv]
    if "curriculum" in gv and base:
        out["grad_var"] = interval_verdicts({m: (-gv["curriculum"], -gv[m]) for m in base})
    if "curriculum" in scores and "sft" in scores:
        out["a"] = interval_verdicts({"sft": (scores["curriculum"], scores["sft"])})
    if "curriculum" in scores and have:
        out["b"] = interval_verdicts({m: (scores["curriculum"], scores[m]) for m in have})
    # issue 31: does re-estimating difficulty online beat the offline curriculum and random mixing
    others = [m for m in ("curriculum", "random") if m in scores]
    out["online"] = (
        interval_verdicts({m: (scores["online"], scores[m]) for m in others}, words=("better", "worse"))
        if "online" in scores and others
        else {}
    )
    return out


def _neg(x: float | None) -> float | None:  # lower is better: compare the negatives
    return None if x is None else -x


def verdicts(
    runs: dict[str, Any], val: dict[str, Any], pred: dict[str, Any], intervals: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Every claim's verdicts. Claim (a)'s driving mIoU and claim (b)'s comparisons follow the
    interval rule (``claim_intervals``: a 95% paired-bootstrap interval, Holm over (b)); the rest
    keep the seed-spread rule (``verdict``)."""
    intervals = intervals or {"a": {}, "b": {}}
    spread = seed_spread(runs)
    spread_acc = seed_spread(runs, "refcoco/val", "acc50")
    out: dict[str, Any] = {"seed_spread_driving_miou": spread, "seed_spread_refcoco_val_acc": spread_acc}
    mi = method_table(runs, ("sft", "curriculum", *CLAIM_B, "oracle"), "test", ("driving",), "miou")
    mi_online = method_table(runs, ("online", "curriculum", "random"), "test", ("driving",), "miou")
    acc = method_table(runs, ("sft", "curriculum"), "test", ("refcoco/val",), "acc50")
    # (a) after the grounding stage, both from its checkpoint on CODA / BDD100K; and the grounding
    # stage itself, GRPO vs SFT from the starting model on the RefCOCO family (one run each)
    g_acc = {
        k: (runs.get(k, {}).get("test", {}).get("refcoco/val", {}) or {}).get("acc50")
        for k in ("grounding", "grounding-sft")
    }
    out["a"] = {
        "driving_miou": {
            "grpo": mi["curriculum"]["driving"][:2],
            "sft": mi["sft"]["driving"][:2],
            **_interval(intervals["a"].get("sft")),
        },
        "refcoco_val_acc": {
            "grpo": acc["curriculum"]["refcoco/val"][:2],
            "sft": acc["sft"]["refcoco/val"][:2],
            "verdict": verdict(acc["curriculum"]["refcoco/val"][0], acc["sft"]["refcoco/val"][0], spread_acc),
        },
        "grounding_refcoco_val_acc": {
            "grpo": g_acc["grounding"],
            "sft": g_acc["grounding-sft"],
            "verdict": verdict(g_acc["grounding"], g_acc["grounding-sft"], spread_acc),
        },
    }
    out["b"] = {
        m: {
            "curriculum": mi["curriculum"]["driving"][:2],
            "baseline": mi[m]["driving"][:2],
            **_interval(intervals["b"].get(m)),
        }
        for m in CLAIM_B
    }
    out["b_online"] = {
        m: {
            "online": mi_online["online"]["driving"][:2],
            "other": mi_online[m]["driving"][:2],
            **_interval(iv),
        }
        for m, iv in (intervals.get("online") or {}).items()
    }
    out["b_oracle"] = {
        m: {
            "oracle": mi["oracle"]["driving"][:2],
            "other": mi[m]["driving"][:2],
            "verdict": verdict(
                mi["oracle"]["driving"][0], mi[m]["driving"][0], spread, ("better", "not better")
            ),
        }
        for m in ("curriculum", "random")
    }
    out["b_grad_var"] = grad_var_claim(runs, intervals.get("grad_var") or {})
    model, heur = scorer_rows(val)
    rho, rho_h = model["spearman_latent"], heur["spearman_latent"]
    ru, ru_h = model["spearman_unread"], heur["spearman_unread"]
    au, au_h = model["auroc_noise"], heur["auroc_noise"]
    pa, pa_h = pred["auroc_s_diff"][0], pred["auroc_h_diff"][0]
    better = ("better", "worse")
    out["c"] = {
        "spearman": rho,
        "spearman_heuristic": rho_h,
        "spearman_target_met": rho is not None and rho >= 0.5,
        "spearman_unread": ru,
        "spearman_unread_heuristic": ru_h,
        "unread_verdict": verdict(ru, ru_h, 0.0, better),
        "auroc": au,
        "auroc_heuristic": au_h,
        "auroc_target_met": au is not None and au >= 0.8,
        "auroc_verdict": verdict(au, au_h, 0.0, better),
        "auroc_test_failure": pa,
        "auroc_test_failure_heuristic": pa_h,
        "test_failure_verdict": verdict(pa, pa_h, 0.0, better),
    }
    return out


def grad_var_claim(runs: dict[str, Any], intervals: dict[str, Any]) -> dict[str, Any]:
    """Claim (b)'s policy-gradient variance: each arm's mean (over seeds) and seed SD of its runs'
    mean ``grad_var_rel``, the estimates per step, and the interval verdict (``claim_intervals``)."""

    def of(m: str, key: str) -> list[float | None]:
        return [r["curve"].get(key) for r in runs.values() if r.get("method") == m and r.get("curve")]

    return {
        m: {
            "curriculum": mean_std(of("curriculum", "grad_var_rel")),
            "baseline": mean_std(of(m, "grad_var_rel")),
            "estimates": mean_std(of("curriculum", "grad_var_n") + of(m, "grad_var_n"))[0],
            **_interval(intervals.get(m)),
        }
        for m in GRAD_VAR_BASELINES
    }


def _interval(iv: dict[str, Any] | None) -> dict[str, Any]:
    """A comparison's interval verdict as the report and summary read it ("not measured" without runs)."""
    if iv is None:
        return {"verdict": "not measured", "diff": None, "ci": None, "p_holm": None}
    return {"verdict": iv["verdict"], "diff": iv["diff"], "ci": iv["ci"], "p_holm": iv["p_holm"]}


def sweep_verdict(rows: list[dict[str, Any]], spread: float | None) -> dict[str, Any]:
    """The paper finds the moderate value best: "agrees" when the moderate value's driving val mIoU
    leads the best other value by more than the seed spread, "does not reproduce" when it trails
    the best by more, else "within noise"."""
    present = [r for r in rows if not r.get("missing") and r.get("driving_val_miou") is not None]
    if len(present) < 2:
        return {"verdict": "not measured"}
    mid = rows[len(rows) // 2]
    if mid not in present:
        return {"verdict": "not measured"}
    best_other = max((r for r in present if r is not mid), key=lambda r: r["driving_val_miou"])
    return {
        "moderate": mid["value"],
        "moderate_miou": mid["driving_val_miou"],
        "best_other": best_other["value"],
        "best_other_miou": best_other["driving_val_miou"],
        "verdict": verdict(mid["driving_val_miou"], best_other["driving_val_miou"], spread),
    }
