"""The reproduction's numbers: pure functions over what the runs left (evaluation
files, metrics, the workspace's score and tier tables, the benchmark's truth). Rendering is
``pipelines.reproduce.report``.

Definitions: a per-sample IoU is ``match_iou`` of the greedy answer (``train.evaluate``); Acc@0.5
is the share of ``rec`` samples with IoU >= 0.5; mIoU is the mean over every sample of the split
(``rec`` and ``ground``). ``driving`` pools the CODA and BDD100K test samples. Means +- sample
standard deviation over seeds.

The verdicts, their rules fixed before any number, are ``pipelines.reproduce.verdicts``.

Over 500 lines because every number the report prints is defined here, each by a short function
over the same per-sample tables; split by claim, those shared readers would be written twice.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from core.workspace import Workspace
from curate.tier import spearman
from pipelines.reproduce.data import BUCKETS, FACTORS, HELD_OUT, LOST, NOISE_KINDS

SPLITS = ("refcoco/val", "refcoco/testA", "refcoco/testB", "coda/test", "bdd100k/test")
# claim (b): the schedules of the paper's Table 4-3 and the other tierings a user would choose from
CLAIM_B = ("random", "easy-only", "hard-only", "full", "heuristic", "pass-rate", "drop-all-wrong")
SPREAD_METHODS = ("curriculum", "random", "easy-only", "hard-only", "full")
FAIL_IOU = 0.5  # a test sample the final model fails: greedy IoU below this


def auroc(score: Sequence[float] | np.ndarray, label: Sequence[bool] | np.ndarray) -> float | None:
    """Area under the ROC curve of ``score`` for ``label`` (Mann-Whitney U with average ranks for
    ties); None without both classes."""
    s = np.asarray(score, dtype=np.float64)
    y = np.asarray(label, dtype=bool)
    keep = np.isfinite(s)
    s, y = s[keep], y[keep]
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return None
    ranks = pl.Series(s).rank("average").to_numpy()
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def mean_std(xs: Sequence[float | None]) -> tuple[float | None, float | None]:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return None, None
    return float(np.mean(xs)), float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0


# ----------------------------------------------------------------------------------------------
# the interval rule (issue 33), fixed before the run it judges: a paired bootstrap over test
# samples and seeds, Holm across a claim's comparisons


# ----------------------------------------------------------------------------------------------
# claim (c): does the difficulty track the truth, find the noise, predict the failures


def _frame(ws: Workspace, sql: str, runs: Sequence[str]) -> pl.DataFrame:
    with ws.connect(read_only=True) as con:
        return pl.from_arrow(con.sql(sql, params={"runs": list(runs)}).to_arrow_table())


SCORED_SQL = (
    "SELECT s.sample_id, s.s_diff, s.iou_mean, s.iou_var, s.iou_max, s.p_sem, m.consensus, m.confidence, "
    "m.filter_reason, m.tier AS tier_model, h.h_diff, h.tier AS tier_heuristic "
    "FROM scores s JOIN tiers m ON m.run_id = s.run_id AND m.sample_id = s.sample_id AND m.scorer = 'model' "
    "JOIN tiers h ON h.run_id = s.run_id AND h.sample_id = s.sample_id AND h.scorer = 'heuristic' "
    "WHERE s.run_id IN (SELECT unnest($runs))"
)


def scored(ws: Workspace, truth: pl.DataFrame, run_ids: Sequence[str]) -> pl.DataFrame:
    """The scored samples of ``run_ids`` with both scorers' difficulty and the benchmark's truth."""
    return (
        _frame(ws, SCORED_SQL, run_ids)
        .join(truth, on="sample_id", how="inner")
        .with_columns(
            noise_evidence=pl.col("consensus").fill_null(0.0)
            * pl.col("confidence").fill_null(0.0)
            * (1 - pl.col("iou_max")),
            flagged_noise=pl.col("filter_reason").fill_null("") == "label_noise",
        )
    )


def _has_kind(kind: str) -> pl.Expr:
    return pl.col("noise").fill_null("").str.split(",").list.contains(kind)


def noise_by_kind(df: pl.DataFrame) -> list[dict[str, Any]]:
    """Per corruption kind (and a relabel split by task): how many, and how well each signal tells
    them from the clean samples: AUROC of S_diff, h_diff, 1 - mean IoU (what IoU sees) and
    1 - P_sem (what the answers' label agreement and confidence see); the ``label_noise`` filter's
    recall on the kind and its precision against the clean samples (kind flagged / (kind flagged +
    clean flagged))."""
    clean = df.filter(~pl.col("corrupted"))
    clean_flagged = int(clean["flagged_noise"].sum())
    groups: list[tuple[str, pl.DataFrame]] = [(k, df.filter(_has_kind(k))) for k in (*NOISE_KINDS, LOST)]
    groups += [
        (f"swap ({t})", df.filter(_has_kind("swap") & (pl.col("task") == t))) for t in ("rec", "ground")
    ]
    rows = []
    for name, sub in groups:
        both = pl.concat([sub.with_columns(_y=pl.lit(True)), clean.with_columns(_y=pl.lit(False))])
        tp = int(sub["flagged_noise"].sum())
        rows.append(
            {
                "kind": name,
                "n": sub.height,
                "auroc_s_diff": auroc(both["s_diff"], both["_y"]),
                "auroc_h_diff": auroc(both["h_diff"], both["_y"]),
                "auroc_iou": auroc(1 - both["iou_mean"], both["_y"]),
                "auroc_p_sem": auroc(1 - both["p_sem"], both["_y"]),
                "iou_mean": float(sub["iou_mean"].mean()) if sub.height else None,
                "recall": tp / sub.height if sub.height else None,
                "precision": tp / (tp + clean_flagged) if sub.height and tp + clean_flagged else None,
            }
        )
    return rows


def validity(
    ws: Workspace, truth: pl.DataFrame, run_ids: Sequence[str], greedy_runs: Sequence[str] = ()
) -> dict[str, Any]:
    """S_diff (model) and h_diff (heuristic) against the latent difficulty, the factors the
    heuristic does not read, and the injected noise, over the scored train samples."""
    df = scored(ws, truth, run_ids)
    out: dict[str, Any] = {"n": df.height, "n_corrupted": int(df["corrupted"].sum())}
    rows = []
    for name, col in (("model (S_diff)", "s_diff"), ("heuristic (h_diff)", "h_diff")):
        r = {
            "scorer": name,
            "spearman_latent": spearman(df[col], df["latent"]),
            "spearman_unread": spearman(df[col], df["latent_unread"]),
        }
        for d in sorted(df["dataset"].unique()):
            sub = df.filter(pl.col("dataset") == d)
            r[f"spearman_{d}"] = spearman(sub[col], sub["latent"])
        for f in FACTORS:
            r[f"spearman_r_{f}"] = spearman(df[col], df[f"r_{f}"])
        r["auroc_noise"] = auroc(df[col], df["corrupted"])
        rows.append(r)
    # reported beside S_diff, never in its place: agreeing, confident answers that all miss the label
    rows.append(
        {
            "scorer": "model noise evidence (consensus x confidence x (1 - max IoU))",
            "auroc_noise": auroc(df["noise_evidence"], df["corrupted"]),
        }
    )
    flagged = df["flagged_noise"]
    tp = int((flagged & df["corrupted"]).sum())
    out["flag"] = {
        "flagged": int(flagged.sum()),
        "true_positives": tp,
        "precision": tp / int(flagged.sum()) if int(flagged.sum()) else None,
        "recall": tp / out["n_corrupted"] if out["n_corrupted"] else None,
    }
    # the share of corrupted samples each tiering puts in its hard tier (what a filter would hit)
    out["corrupted_in_hard"] = {
        key: float(df.filter(pl.col("corrupted"))[f"tier_{key}"].eq("hard").mean() or 0.0)
        for key in ("model", "heuristic")
    }
    out["by_noise_kind"] = noise_by_kind(df)
    # what the scores can see: a sample's answers spread only where the model is sometimes right
    out["model_iou_mean"] = float(df["iou_mean"].mean()) if df.height else None
    out["share_ever_right"] = float((df["iou_max"] >= 0.5).mean()) if df.height else None
    out["share_all_below_0_1"] = float((df["iou_max"] < 0.1).mean()) if df.height else None
    out["filtered"] = {r: int(n) for r, n in df.group_by("filter_reason").len().iter_rows() if r is not None}
    out["rows"] = rows
    out["label_quality"] = label_noise_claim(ws, truth, run_ids, greedy_runs)
    return out


def label_noise_claim(
    ws: Workspace, truth: pl.DataFrame, run_ids: Sequence[str], greedy_runs: Sequence[str] = ()
) -> dict[str, Any]:
    """Claim (c)'s label-error half on the same G answers: AUROC of label quality, S_diff and
    cleanlab's object-detection score for corrupted vs clean (overall and per kind), the
    ``label_noise`` filter's precision and recall, and cleanlab's ``find_label_issues`` at its
    defaults (``pipelines.label_threshold.noise_measures``), and cleanlab on the greedy answers of
    ``greedy_runs`` for the same samples. cleanlab is optional (``.[noise]``): without it its
    entries are absent."""
    import importlib.util

    from pipelines.label_threshold import answers, noise_measures

    rollouts, samples = answers(ws, run_ids)
    with_cleanlab = importlib.util.find_spec("cleanlab") is not None
    greedy = answers(ws, greedy_runs)[0] if greedy_runs else None
    measures, _ = noise_measures(
        rollouts, samples, truth, with_cleanlab=with_cleanlab, greedy_rollouts=greedy
    )
    return measures


def predictive(
    ws: Workspace, truth: pl.DataFrame, test_runs: Sequence[str], evals: dict[str, str]
) -> dict[str, Any]:
    """Claim (c)'s question a user asks: does the score find what the model will get wrong? The
    scorer's G answers on the test samples (no training on them) give S_diff and h_diff; for each
    trained run in ``evals`` ({run: its test evaluation file}), the AUROC of each score for "the
    run's greedy IoU < FAIL_IOU" on the driving test samples; then the mean over the runs."""
    df = scored(ws, truth, test_runs).select("sample_id", "s_diff", "h_diff", "latent", "latent_unread")
    per_run = {}
    for run, path in sorted(evals.items()):
        ev = per_sample(path).join(df, on="sample_id", how="inner")
        fail = ev["iou"] < FAIL_IOU
        per_run[run] = {
            "n": ev.height,
            "fail_share": float(fail.mean()) if ev.height else None,
            "auroc_s_diff": auroc(ev["s_diff"], fail),
            "auroc_h_diff": auroc(ev["h_diff"], fail),
        }
    return {
        "n_test_scored": df.height,
        "spearman_s_diff_latent": spearman(df["s_diff"], df["latent"]),
        "spearman_h_diff_latent": spearman(df["h_diff"], df["latent"]),
        "auroc_s_diff": mean_std([r["auroc_s_diff"] for r in per_run.values()]),
        "auroc_h_diff": mean_std([r["auroc_h_diff"] for r in per_run.values()]),
        "runs": per_run,
    }


# ----------------------------------------------------------------------------------------------
# evaluation results


def per_sample(path: str | Path) -> pl.DataFrame:
    d = json.loads(Path(path).read_text())
    return pl.DataFrame(
        [{k: s[k] for k in ("sample_id", "dataset", "split", "task", "iou", "ok")} for s in d["samples"]],
        schema={
            "sample_id": pl.String,
            "dataset": pl.String,
            "split": pl.String,
            "task": pl.String,
            "iou": pl.Float64,
            "ok": pl.Boolean,
        },
    )


def arm_scores(
    results: dict[str, dict[str, Any]], methods: Sequence[str], which: str = "test"
) -> dict[str, np.ndarray]:
    """{method: [seeds, n] per-sample IoU on the driving (CODA + BDD100K) ``which`` samples}, the
    columns in one sample order for every arm: what the paired bootstrap of the verdicts resamples.
    A method with no finished run is left out."""

    def row(r: dict[str, Any]) -> np.ndarray | None:
        if which not in r.get("evals", {}):
            return None
        df = per_sample(r["evals"][which]).filter(pl.col("dataset").is_in(["coda", "bdd100k"]))
        return df.sort("sample_id")["iou"].to_numpy()

    return _stack_runs(results, methods, row)


def _stack_runs(
    results: dict[str, dict[str, Any]],
    methods: Sequence[str],
    row: Callable[[dict[str, Any]], np.ndarray | None],
) -> dict[str, np.ndarray]:
    """{method: [seeds, n]}: ``row`` of each finished run of the method (None: the run has none),
    stacked in run-name order; a method without rows, or whose rows differ in length, is left out."""
    out = {}
    for meth in methods:
        rows = [row(r) for name, r in sorted(results.items()) if "error" not in r and method_of(name) == meth]
        rows = [x for x in rows if x is not None]
        if rows and len({len(x) for x in rows}) == 1:
            out[meth] = np.stack(rows)
    return out


def grad_var_series(results: dict[str, dict[str, Any]], methods: Sequence[str]) -> dict[str, np.ndarray]:
    """{method: [seeds, steps] relative policy-gradient variance (``grad_var_rel``: the trace of
    the covariance of a step's per-prompt gradient estimates over the squared norm of their mean)
    at every measured step}, for the arms whose runs measured it on equal steps."""

    def row(r: dict[str, Any]) -> np.ndarray | None:
        if r.get("job", {}).get("kind") != "grpo":
            return None
        xs = [m["grad_var_rel"] for m in r.get("metrics", []) if m.get("grad_var_rel") is not None]
        return np.asarray(xs, dtype=float) if xs else None

    return _stack_runs(results, methods, row)


def held_out_gains(
    ws: Workspace,
    truth: pl.DataFrame,
    results: dict[str, dict[str, Any]],
    methods: Sequence[str],
    start: str,
    split: str = "test",
) -> dict[str, dict[str, dict[str, Any]]]:
    """{factor: {method: {"unseen": (mean, sd, n), "seen": ...}}}: each method's gain in driving
    IoU on ``split`` (the evaluation of that name: test, or the gate's val) over the run ``start``
    (the checkpoint every run starts from) on the samples that hold a factor the starting model
    never saw (``data.HELD_OUT``) and on those that do not; mean and sample SD over seeds of each
    run's mean per-sample gain, and the samples counted."""
    if start not in results or "error" in results[start] or split not in results[start].get("evals", {}):
        return {}
    base = per_sample(results[start]["evals"][split]).filter(pl.col("dataset").is_in(["coda", "bdd100k"]))
    with ws.connect(read_only=True) as con:
        cats = dict(con.execute("SELECT sample_id, category FROM samples").fetchall())
    fog = dict(zip(truth["sample_id"], truth["fog"], strict=True))
    base = base.select("sample_id", pl.col("iou").alias("start"))
    flags = {
        name: {s: has(cats.get(s) or "", fog.get(s) or 0.0) for s in base["sample_id"]}
        for name, has in HELD_OUT.items()
    }
    out: dict[str, dict[str, dict[str, Any]]] = {name: {} for name in HELD_OUT}
    for meth in methods:
        gains: dict[str, dict[bool, list[float]]] = {name: {True: [], False: []} for name in HELD_OUT}
        for name, r in sorted(results.items()):
            if "error" in r or method_of(name) != meth or split not in r.get("evals", {}):
                continue
            df = (
                per_sample(r["evals"][split])
                .join(base, on="sample_id")
                .with_columns(gain=pl.col("iou") - pl.col("start"))
            )
            for factor, flag in flags.items():
                has = df["sample_id"].replace_strict(flag, return_dtype=pl.Boolean)
                for side in (True, False):
                    sub = df.filter(has == side)
                    if sub.height:
                        gains[factor][side].append(float(sub["gain"].mean()))
        for factor, flag in flags.items():
            n = {side: sum(v == side for v in flag.values()) for side in (True, False)}
            out[factor][meth] = {
                ("unseen" if side else "seen"): (*mean_std(gains[factor][side]), n[side])
                for side in (True, False)
            }
    return out


def split_metrics(samples: pl.DataFrame, truth: pl.DataFrame) -> dict[str, dict[str, float | None]]:
    """{group: {acc50, miou, format}}: every dataset/split, ``driving`` (CODA + BDD100K test or
    val) and the driving samples by latent-difficulty bucket."""
    df = samples.join(truth.select("sample_id", "bucket"), on="sample_id", how="left").with_columns(
        group=pl.col("dataset") + "/" + pl.col("split")
    )
    drive = df.filter(pl.col("dataset").is_in(["coda", "bdd100k"]))
    groups = {g: df.filter(pl.col("group") == g) for g in sorted(df["group"].unique())}
    groups["driving"] = drive
    # RefCOCO's three evaluation splits together: the grounding stage judged on all, not val alone
    ref = df.filter((pl.col("dataset") == "refcoco") & pl.col("split").is_in(["val", "testA", "testB"]))
    if ref.height:
        groups["refcoco/pooled"] = ref
    for b in BUCKETS:
        groups[f"driving/{b}"] = drive.filter(pl.col("bucket") == b)
    out = {}
    for g, sub in groups.items():
        rec = sub.filter(pl.col("task") == "rec")
        out[g] = {
            "n": sub.height,
            "acc50": float((rec["iou"] >= 0.5).mean()) if rec.height else None,
            "miou": float(sub["iou"].mean()) if sub.height else None,
            "format": float(sub["ok"].mean()) if sub.height else None,
        }
    return out


def curve_stats(metrics: list[dict[str, Any]]) -> dict[str, float | None]:
    """Training-time summaries: mean reward / IoU of the last quarter; over the run, the mean
    policy-gradient variance (``grad_var``, over the steps that measured it; also relative to the
    squared gradient norm), reward std and share of zero-spread groups."""
    if not metrics:
        return {}
    q = metrics[-max(1, len(metrics) // 4) :]

    def m(rows, k):
        xs = [r[k] for r in rows if r.get(k) is not None]
        return float(np.mean(xs)) if xs else None

    return {
        "reward_last": m(q, "reward"),
        "iou_last": m(q, "iou"),
        "format_last": m(q, "format"),
        "grad_var": m(metrics, "grad_var"),
        "grad_var_rel": m(metrics, "grad_var_rel"),
        "grad_var_n": m(metrics, "grad_var_n"),  # gradient estimates per measured step (prompts)
        "reward_std": m(metrics, "reward_std"),
        "grad_norm": m(metrics, "grad_norm"),
        "zero_spread": m(metrics, "zero_spread"),
        "loss_last": m(q, "loss"),
        "truncated": m(metrics, "truncated"),  # share of answers cut at max_new_tokens, over the run
    }


def method_of(name: str) -> str:
    """A job's method: its name without the seed suffix (sweeps and the grounding runs keep theirs)."""
    if name.startswith("sweep-") or name.startswith("grounding"):
        return name
    return name.rsplit("-s", 1)[0]


def collect(results: dict[str, dict[str, Any]], truth: pl.DataFrame, base: dict[str, str]) -> dict[str, Any]:
    """{name: {"method", "seed", "test": split metrics, "val": ..., "curve": ...}} for every job."""
    runs: dict[str, Any] = {"base-s0": {"method": "base", "seed": 0, "curve": {}}}
    for which, path in base.items():
        runs["base-s0"][which] = split_metrics(per_sample(path), truth)
    for name, r in results.items():
        if "error" in r:
            runs[name] = {"method": method_of(name), "error": r["error"]}
            continue
        job = r["job"]
        entry: dict[str, Any] = {
            "method": method_of(job["name"]),
            "seed": job["seed"],
            "kind": job["kind"],
            "curve": curve_stats(r["metrics"]) if job["kind"] == "grpo" else {},
            "train_s": r["train_s"],
        }
        for which, path in r["evals"].items():
            entry[which] = split_metrics(per_sample(path), truth)
        runs[name] = entry
    return runs


def method_table(
    runs: dict[str, Any], methods: Sequence[str], which: str, groups: Sequence[str], metric: str
) -> dict[str, dict[str, tuple[float | None, float | None, int]]]:
    """{method: {group: (mean, std, n)}} over the seeds of each method."""
    table = {}
    for meth in methods:
        rows = [r for r in runs.values() if r.get("method") == meth and which in r]
        table[meth] = {}
        for g in groups:
            vals = [r[which].get(g, {}).get(metric) for r in rows]
            m, s = mean_std(vals)
            table[meth][g] = (m, s, len([v for v in vals if v is not None]))
    return table


def seed_spread(runs: dict[str, Any], group: str = "driving", metric: str = "miou") -> float | None:
    """The pooled standard deviation over seeds of claim (b)'s schedules: sqrt(mean of each
    method's variance over its seeds); 0.0 with one seed (nothing to pool), None if unmeasured."""
    t = method_table(runs, SPREAD_METHODS, "test", (group,), metric)
    sds = [t[m][group][1] for m in SPREAD_METHODS if t[m][group][1] is not None]
    return float(math.sqrt(np.mean(np.square(sds)))) if sds else None


# ----------------------------------------------------------------------------------------------
# verdicts


def scorer_rows(val: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``validity``'s rows of S_diff and of h_diff (its first two)."""
    return val["rows"][0], val["rows"][1]


def sweep_table(runs: dict[str, Any], settings: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """{knob: [{value, metrics on val, curve stats}]}, the default point from the curriculum run."""
    default = {k: settings[k] for k in ("lr", "iou_weight", "beta", "stages")}
    base_run = runs.get(f"curriculum-s{settings['seeds'][0]}")
    out = {}
    for knob, values in settings["sweeps"].items():
        rows = []
        for v in values:
            r = base_run if v == default[knob] else runs.get(f"sweep-{knob}-{v:g}")
            if r is None or "error" in r or "val" not in r:
                rows.append({"value": v, "missing": True})
                continue
            vm = r["val"]
            rows.append(
                {
                    "value": v,
                    "default": v == default[knob],
                    "refcoco_val_acc50": vm.get("refcoco/val", {}).get("acc50"),
                    "coda_val_miou": vm.get("coda/val", {}).get("miou"),
                    "bdd_val_miou": vm.get("bdd100k/val", {}).get("miou"),
                    "driving_val_miou": vm.get("driving", {}).get("miou"),
                    "format": vm.get("driving", {}).get("format"),
                    **{k: r["curve"].get(k) for k in ("reward_last", "grad_var", "reward_std", "grad_norm")},
                }
            )
        out[knob] = rows
    return out


def summary(
    *,
    generated_at: str,
    quick: bool,
    val: dict[str, Any],
    pred: dict[str, Any],
    runs: dict[str, Any],
    verdict_: dict[str, Any],
    cost_minutes: float,
    seeds: dict[str, list[int]] | None = None,
) -> dict[str, Any]:
    """``summary.json``: the fixed keys regressions are tracked by (issue 15), floats or null."""

    def f(x: Any) -> float | None:
        return None if x is None or not math.isfinite(float(x)) else float(x)

    def mean(method: str, group: str, metric: str) -> float | None:
        return f(method_table(runs, (method,), "test", (group,), metric)[method][group][0])

    def ci(v: dict[str, Any] | None) -> list[float] | None:
        return [f(x) for x in v["ci"]] if v and v.get("ci") else None

    start = (runs.get("grounding", {}).get("test", {}).get("driving") or {}).get("miou")
    lq = val.get("label_quality") or {}
    model, heur = scorer_rows(val)
    return {
        "generated_at": generated_at,
        "quick": bool(quick),
        "seeds": seeds or {},
        "start_driving_miou": f(start),
        "scorer": {
            "mean_iou": f(val["model_iou_mean"]),
            "share_any_iou_ge_0_5": f(val["share_ever_right"]),
            "share_all_iou_lt_0_1": f(val["share_all_below_0_1"]),
        },
        "claim_a": {
            "grpo_curriculum_driving_miou": mean("curriculum", "driving", "miou"),
            "sft_driving_miou": mean("sft", "driving", "miou"),
            "grpo_refcoco_val_acc": mean("curriculum", "refcoco/val", "acc50"),
            "sft_refcoco_val_acc": mean("sft", "refcoco/val", "acc50"),
            "grpo_minus_sft_ci": ci(verdict_.get("a", {}).get("driving_miou")),
        },
        "claim_b": {
            "curriculum_driving_miou": mean("curriculum", "driving", "miou"),
            "random_driving_miou": mean("random", "driving", "miou"),
            "full_driving_miou": mean("full", "driving", "miou"),
            "easy_only_driving_miou": mean("easy-only", "driving", "miou"),
            "hard_only_driving_miou": mean("hard-only", "driving", "miou"),
            "seed_spread_driving_miou": f(verdict_["seed_spread_driving_miou"]),
            "curriculum_minus_random_ci": ci(verdict_.get("b", {}).get("random")),
        },
        "claim_c": {
            "rho_s_diff_latent": f(model["spearman_latent"]),
            "rho_h_diff_latent": f(heur["spearman_latent"]),
            "rho_s_diff_unread_factors": f(model["spearman_unread"]),
            "rho_h_diff_unread_factors": f(heur["spearman_unread"]),
            "auroc_s_diff_test_failure": f(pred["auroc_s_diff"][0]),
            "auroc_h_diff_test_failure": f(pred["auroc_h_diff"][0]),
            "auroc_noise_s_diff": f(model["auroc_noise"]),
            "auroc_noise_h_diff": f(heur["auroc_noise"]),
            "auroc_noise_label_quality": f((lq.get("auroc_noise_label_quality") or {}).get("all")),
            "auroc_noise_cleanlab": f((lq.get("auroc_noise_cleanlab") or {}).get("all")),
            "auroc_noise_cleanlab_greedy": f((lq.get("auroc_noise_cleanlab_greedy") or {}).get("all")),
            "noise_filter_precision": f(lq.get("noise_filter_precision")),
            "noise_filter_recall": f(lq.get("noise_filter_recall")),
        },
        "cost_minutes": f(cost_minutes),
    }
