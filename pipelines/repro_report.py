"""The reproduction's numbers, tables, curves and claim-by-claim report (``pipelines.reproduce``).

Pure functions over what the runs left (evaluation files, metrics, the workspace's score and tier
tables, the benchmark's truth), then ``write(out, ...)``:

    report.md         claim by claim: what the paper says, what the miniature measured, a verdict
    results.json      every number of the report, and the settings and the command that made it
    tables/*.csv      the tables of the report
    curves.png        reward, IoU and policy-gradient variance per step, per method (mean of seeds)
    sweeps.png        the four ablation sweeps on val

Definitions: a per-sample IoU is ``match_iou`` of the greedy answer (``train.evaluate``); Acc@0.5
is the share of ``rec`` samples with IoU >= 0.5; mIoU is the mean over every sample of the split
(``rec`` and ``ground``). ``driving`` pools the CODA and BDD100K test samples. Means +- sample
standard deviation over seeds (n = number of seeds; with one seed the std is 0). A verdict says
"agrees" when the direction the paper claims holds for the seed means; "within noise" when the
gap is smaller than the larger of the two seed standard deviations.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from curate.tier import spearman
from curate.workspace import Workspace, write_file_atomic

METHOD_NAMES = {
    "base": "starting model",
    "sft": "SFT",
    "random": "GRPO, random mixing",
    "easy-only": "GRPO, easy only",
    "hard-only": "GRPO, hard only",
    "full": "GRPO, full set",
    "curriculum": "GRPO, curriculum",
    "oracle": "GRPO, curriculum by true difficulty (control)",
}
SWEEP_NAMES = {
    "lr": "learning rate",
    "iou_weight": "IoU reward weight",
    "beta": "KL coefficient",
    "stages": "curriculum stages (stage length = steps / stages)",
}
SPLITS = ("refcoco/val", "refcoco/testA", "refcoco/testB", "coda/test", "bdd100k/test")


# ----------------------------------------------------------------------------------------------
# statistics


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


def mean_std(xs: Sequence[float]) -> tuple[float | None, float | None]:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return None, None
    return float(np.mean(xs)), float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0


def fmt_ms(m: float | None, s: float | None, pct: bool = True) -> str:
    if m is None:
        return "—"
    k = 100.0 if pct else 1.0
    return f"{m * k:.1f} ± {s * k:.1f}" if pct else f"{m:.3f} ± {s:.3f}"


# ----------------------------------------------------------------------------------------------
# claim (c): difficulty validity


def validity(ws: Workspace, truth: pl.DataFrame, run_id: str) -> dict[str, Any]:
    """S_diff (model) and h_diff (heuristic) against the latent difficulty and the injected noise,
    over the scored train samples."""
    with ws.connect(read_only=True) as con:
        frame = pl.from_arrow(
            con.sql(
                "SELECT s.sample_id, s.s_diff, s.iou_mean, s.iou_var, s.iou_max, s.p_sem, "
                "m.consensus, m.confidence, m.filter_reason, m.tier AS tier_model, h.h_diff, h.tier AS tier_heuristic "
                "FROM scores s JOIN tiers m ON m.run_id = s.run_id AND m.sample_id = s.sample_id AND m.scorer = 'model' "
                "JOIN tiers h ON h.run_id = s.run_id AND h.sample_id = s.sample_id AND h.scorer = 'heuristic' "
                "WHERE s.run_id = $run",
                params={"run": run_id},
            ).to_arrow_table()
        )
    df = frame.join(truth, on="sample_id", how="inner").with_columns(
        noise_evidence=pl.col("consensus").fill_null(0.0)
        * pl.col("confidence").fill_null(0.0)
        * (1 - pl.col("iou_max")),
        flagged_noise=pl.col("filter_reason") == "label_noise",
    )
    scorers = {"model (S_diff)": "s_diff", "heuristic (h_diff)": "h_diff"}
    out: dict[str, Any] = {"n": df.height, "n_corrupted": int(df["corrupted"].sum())}
    rows = []
    for name, col in scorers.items():
        r = {"scorer": name, "spearman_latent": spearman(df[col], df["latent"])}
        for d in sorted(df["dataset"].unique()):
            sub = df.filter(pl.col("dataset") == d)
            r[f"spearman_{d}"] = spearman(sub[col], sub["latent"])
        for f in ("size", "occlusion", "truncation", "weather", "clutter", "expression"):
            r[f"spearman_r_{f}"] = spearman(df[col], df[f"r_{f}"])
        r["auroc_noise"] = auroc(df[col], df["corrupted"])
        rows.append(r)
    # the model's noise detector: agreeing, confident answers that all miss the annotation
    ev = {"scorer": "model noise evidence (consensus x confidence x (1 - max IoU))"}
    ev["auroc_noise"] = auroc(df["noise_evidence"], df["corrupted"])
    rows.append(ev)
    flagged = df["flagged_noise"].fill_null(False)
    tp = int((flagged & df["corrupted"]).sum())
    out["flag"] = {
        "flagged": int(flagged.sum()),
        "true_positives": tp,
        "precision": tp / int(flagged.sum()) if int(flagged.sum()) else None,
        "recall": tp / out["n_corrupted"] if out["n_corrupted"] else None,
    }
    # the share of corrupted samples each tiering puts in its hard tier (what a filter would hit)
    out["corrupted_in_hard"] = {
        name: float(df.filter(pl.col("corrupted"))[f"tier_{key}"].eq("hard").mean() or 0.0)
        for name, key in (("model", "model"), ("heuristic", "heuristic"))
    }
    by_kind = (
        df.filter(pl.col("corrupted"))
        .group_by("noise")
        .agg(
            pl.len().alias("n"),
            pl.col("flagged_noise").fill_null(False).mean().alias("flagged"),
            pl.col("iou_mean").mean().alias("iou_mean"),
        )  # fmt: skip
        .sort("noise")
    )
    out["by_noise_kind"] = by_kind.to_dicts()
    # what the scores can see: a sample's answers spread only where the model is sometimes right
    out["model_iou_mean"] = float(df["iou_mean"].mean())
    out["share_ever_right"] = float((df["iou_max"] >= 0.5).mean())
    out["filtered"] = {r: int(n) for r, n in df.group_by("filter_reason").len().iter_rows() if r is not None}
    out["rows"] = rows
    return out


# ----------------------------------------------------------------------------------------------
# evaluation results


def per_sample(path: str | Path) -> pl.DataFrame:
    d = json.loads(Path(path).read_text())
    return pl.DataFrame(
        [{k: s[k] for k in ("sample_id", "dataset", "split", "task", "iou", "ok")} for s in d["samples"]],
        schema={"sample_id": pl.String, "dataset": pl.String, "split": pl.String, "task": pl.String,
                "iou": pl.Float64, "ok": pl.Boolean},
    )  # fmt: skip


def split_metrics(samples: pl.DataFrame, truth: pl.DataFrame) -> dict[str, dict[str, float | None]]:
    """{group: {acc50, miou, format}}: every dataset/split, ``driving`` (CODA + BDD100K test or
    val) and the driving samples by latent-difficulty bucket."""
    df = samples.join(truth.select("sample_id", "bucket"), on="sample_id", how="left").with_columns(
        group=pl.col("dataset") + "/" + pl.col("split")
    )
    drive = df.filter(pl.col("dataset").is_in(["coda", "bdd100k"]))
    groups = {g: df.filter(pl.col("group") == g) for g in sorted(df["group"].unique())}
    groups["driving"] = drive
    for b in ("easy", "medium", "hard"):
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
        "reward_std": m(metrics, "reward_std"),
        "grad_norm": m(metrics, "grad_norm"),
        "zero_spread": m(metrics, "zero_spread"),
        "loss_last": m(q, "loss"),
    }


def collect(results: dict[str, dict[str, Any]], truth: pl.DataFrame, base: dict[str, str]) -> dict[str, Any]:
    """{name: {"method", "seed", "test": split metrics, "val": ..., "curve": ...}} for every job."""
    runs: dict[str, Any] = {"base-s0": {"method": "base", "seed": 0, "curve": {}}}
    for which, path in base.items():
        runs["base-s0"][which] = split_metrics(per_sample(path), truth)
    for name, r in results.items():
        if "error" in r:
            runs[name] = {"method": name.rsplit("-s", 1)[0], "error": r["error"]}
            continue
        job = r["job"]
        entry: dict[str, Any] = {
            "method": job["name"].rsplit("-s", 1)[0] if not job["name"].startswith("sweep-") else job["name"],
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
):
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


# ----------------------------------------------------------------------------------------------
# verdicts


def _verdict(
    better: tuple[float | None, float | None],
    worse: tuple[float | None, float | None],
    words: tuple[str, str] = ("agrees", "does not reproduce"),
) -> str:
    """``words[0]`` when ``better``'s mean exceeds ``worse``'s, else ``words[1]``; "(within noise)"
    when the gap is no larger than the larger of the two standard deviations."""
    (mb, sb), (mw, sw) = better, worse
    if mb is None or mw is None:
        return "not measured"
    gap = mb - mw
    noise = max(sb or 0.0, sw or 0.0)
    if gap > 0:
        return words[0] + (" (within noise)" if gap <= noise else "")
    return words[1] + (" (within noise)" if -gap <= noise else "")


def verdicts(runs: dict[str, Any], val: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    acc = method_table(runs, ("sft", "curriculum"), "test", SPLITS[:3], "acc50")
    out["a"] = {
        g: {"grpo": acc["curriculum"][g][:2], "sft": acc["sft"][g][:2],
            "verdict": _verdict(acc["curriculum"][g][:2], acc["sft"][g][:2])}
        for g in SPLITS[:3]
    }  # fmt: skip
    drive = method_table(runs, ("sft", "curriculum"), "test", ("driving",), "miou")
    out["a_driving"] = _verdict(drive["curriculum"]["driving"][:2], drive["sft"]["driving"][:2])
    mi = method_table(
        runs,
        ("curriculum", "random", "easy-only", "hard-only", "full", "oracle"),
        "test",
        ("driving",),
        "miou",
    )
    cur = mi["curriculum"]["driving"][:2]
    out["b"] = {m: {"curriculum": cur, "baseline": mi[m]["driving"][:2], "verdict": _verdict(cur, mi[m]["driving"][:2])}
                for m in ("random", "easy-only", "hard-only", "full")}  # fmt: skip
    orc = mi["oracle"]["driving"][:2]
    out["b_oracle"] = {m: {"oracle": orc, "other": mi[m]["driving"][:2], "verdict": _verdict(orc, mi[m]["driving"][:2], ("better", "not better"))}
                       for m in ("curriculum", "random")}  # fmt: skip
    pg = {
        m: mean_std(
            [r["curve"].get("grad_var") for r in runs.values() if r.get("method") == m and r.get("curve")]
        )
        for m in ("curriculum", "random", "full")
    }
    # the paper: lower policy-gradient variance with the curriculum (a lower value is "better");
    # grad_var is the variance of the micro-batch gradient estimates (train.losses.gradient_variance)
    out["b_grad_var"] = {
        m: {"curriculum": pg["curriculum"], "baseline": pg[m],
            "verdict": _verdict((-pg["curriculum"][0], pg["curriculum"][1]), (-pg[m][0], pg[m][1]))
            if pg[m][0] is not None and pg["curriculum"][0] is not None else "not measured"}
        for m in ("random", "full")
    }  # fmt: skip
    model = next(r for r in val["rows"] if r["scorer"].startswith("model (S_diff)"))
    heur = next(r for r in val["rows"] if r["scorer"].startswith("heuristic"))
    evid = next(r for r in val["rows"] if r["scorer"].startswith("model noise"))
    rho, rho_h = model["spearman_latent"], heur["spearman_latent"]
    au = max((x for x in (model["auroc_noise"], evid["auroc_noise"]) if x is not None), default=None)
    au_h = heur["auroc_noise"]
    out["c"] = {
        "spearman": rho, "spearman_heuristic": rho_h, "auroc": au, "auroc_heuristic": au_h,
        "spearman_target_met": rho is not None and rho >= 0.5,
        "auroc_target_met": au is not None and au >= 0.8,
        "beats_heuristic_spearman": rho is not None and rho_h is not None and rho > rho_h,
        "beats_heuristic_auroc": au is not None and au_h is not None and au > au_h,
    }  # fmt: skip
    return out


def sweep_table(runs: dict[str, Any], settings: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """{knob: [{value, metrics on val, curve stats}]}, the default point from the curriculum run."""
    default = {"lr": settings["lr"], "iou_weight": settings["iou_weight"], "beta": settings["beta"],
               "stages": settings["stages"]}  # fmt: skip
    first = settings["seeds"][0]
    base_run = runs.get(f"curriculum-s{first}")
    out = {}
    for knob, values in settings["sweeps"].items():
        rows = []
        for v in values:
            r = base_run if v == default[knob] else runs.get(f"sweep-{knob}-{v:g}")
            if r is None or "error" in r or "val" not in r:
                rows.append({"value": v, "missing": True})
                continue
            vm = r["val"]
            rows.append({
                "value": v, "default": v == default[knob],
                "refcoco_val_acc50": vm.get("refcoco/val", {}).get("acc50"),
                "coda_val_miou": vm.get("coda/val", {}).get("miou"),
                "bdd_val_miou": vm.get("bdd100k/val", {}).get("miou"),
                "driving_val_miou": vm.get("driving", {}).get("miou"),
                "format": vm.get("driving", {}).get("format"),
                **{k: r["curve"].get(k) for k in ("reward_last", "grad_var", "reward_std", "grad_norm")},
            })  # fmt: skip
        out[knob] = rows
    return out


# ----------------------------------------------------------------------------------------------
# pictures


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    if len(y) < k or k < 2:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    head = [np.mean(y[: i + 1]) for i in range(k - 1)]
    return np.concatenate([head, (c[k:] - c[:-k]) / k])


def plot_curves(results: dict[str, dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (
        ("reward", "reward"),
        ("iou", "IoU of the rollouts"),
        ("grad_var", "policy-gradient variance (across micro-batches)"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for meth in ("curriculum", "random", "easy-only", "hard-only", "full", "oracle"):
        runs = [r for n, r in results.items() if n.startswith(f"{meth}-s") and "metrics" in r]
        if not runs:
            continue
        n = min(len(r["metrics"]) for r in runs)
        if n == 0:
            continue
        for ax, (k, title) in zip(axes, keys, strict=True):
            # grad_var is measured every grad_var_every steps (null between): plot the steps that have it
            y = np.array(
                [[np.nan if m.get(k) is None else float(m[k]) for m in r["metrics"][:n]] for r in runs]
            )
            have = ~np.isnan(y).any(0)
            if not have.any():
                continue
            y = y[:, have].mean(0)
            ax.plot(np.arange(1, n + 1)[have], _smooth(y, max(1, len(y) // 20)), label=METHOD_NAMES[meth])
            ax.set_title(title)
            ax.set_xlabel("step")
    axes[0].legend(fontsize=8)
    fig.suptitle("GRPO training curves (mean over seeds, moving average)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_sweeps(sweeps: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(sweeps), figsize=(4 * max(1, len(sweeps)), 3.6), squeeze=False)
    for ax, (knob, rows) in zip(axes[0], sweeps.items(), strict=True):
        rows = [r for r in rows if not r.get("missing")]
        xs = [str(r["value"]) for r in rows]
        for key, label in (
            ("driving_val_miou", "driving val mIoU"),
            ("refcoco_val_acc50", "RefCOCO val Acc@0.5"),
        ):
            ax.plot(xs, [r.get(key) or 0.0 for r in rows], marker="o", label=label)
        ax.set_title(SWEEP_NAMES.get(knob, knob), fontsize=9)
        ax.set_ylim(bottom=0)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# the report


def _finite(x: Any) -> Any:
    """NaN / inf -> None, recursively (results.json is strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _md_table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(" --- " for _ in head) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _csv(path: Path, head: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.DataFrame([list(map(str, r)) for r in rows], schema=list(head), orient="row").write_csv(path)


def _f(x: float | None, pct: bool = False, nd: int = 3) -> str:
    if x is None:
        return "—"
    return f"{100 * x:.1f}" if pct else f"{x:.{nd}f}"


def write(
    out: Path, *, settings: dict[str, Any], curation: dict[str, Any], truth: pl.DataFrame, ws: Workspace,
    base: dict[str, str], results: dict[str, dict[str, Any]], timings: list[dict[str, Any]], command: str,
    jobs: int = 1,
) -> Path:  # fmt: skip
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spent = {
        k: sum(t["seconds"] for t in timings if t["phase"] == k)
        for k in dict.fromkeys(t["phase"] for t in timings)
    }
    n_calls = sum(t["phase"] == "invocation" for t in timings)
    # the phases whose output this report uses (a superseded setting's phase stays in timings.json)
    used = {
        "pretrain",
        "curate",
        "train + evaluate",
        *(f"scorer +{k}" for k in settings.get("scorer_steps", ())),
    }
    elapsed_s = sum(v for k, v in spent.items() if k in used)
    all_s = spent.get("invocation", 0.0) + spent.get("pretrain", 0.0)
    val = validity(ws, truth, curation["score_run"])
    runs = collect(results, truth, base)
    verdict = verdicts(runs, val, settings)
    sweeps = sweep_table(runs, settings)
    seeds = len(settings["seeds"])
    md: list[str] = []
    quick = settings["quick"]
    md.append("# Miniature reproduction of the paper's claims\n")
    if quick:
        md.append("**QUICK MODE**: a tiny benchmark and a few optimizer steps, one seed. These numbers show "
                  "that the pipeline runs; they say nothing about the claims.\n")  # fmt: skip
    start = (
        f"`{settings['base_model']}`" if settings.get("base_model") else
        f"the embedded tiny InternVL (1.5M parameters) after {settings['pretrain_steps']} SFT steps on a clean "
        "corpus of other scenes (benchmark seed + 1; `reproduce.base_model`)"
    )  # fmt: skip
    md.append(
        f"Produced by `{command}`: {elapsed_s / 60:.1f} min of work on this machine, pre-training included, "
        f"over {n_calls} invocation(s) (see Cost). Benchmark: "
        f"`pipelines.repro_data` seed {settings['bench_seed']}, {100 * settings['noise']:.0f}% corrupted train "
        f"boxes; {truth.height} samples ({truth.filter(pl.col('split') == 'train').height} train). Starting "
        f"model: {start}. Every run: {settings['steps']} optimizer steps of "
        f"{settings['batch_size'] // settings['group_size']} prompts (GRPO: G = {settings['group_size']} "
        f"answers each; SFT: the same prompts with their labels), AdamW, 10% warm-up then cosine, "
        f"lr {settings['lr']:g} (SFT {settings['sft_lr']:g}), KL beta {settings['beta']:g}, reward "
        f"{settings['iou_weight']:g} x IoU + {settings['format_weight']:g} x format; {seeds} seed(s). The GRPO "
        f"methods read the manifests `curate manifest --schedule S` wrote from the same score run "
        f"(same rows, same steps: {max(1, settings['steps'] // 10)} grounding steps on RefCOCO first); SFT "
        f"draws the prompts of the curriculum run of its seed (its plan, seed and prompts per step, through "
        f"GRPO's sampler). Test numbers: greedy answers on the test splits; sweeps: val splits. "
        f"± is the standard deviation over seeds.\n"
    )
    # ---- claim (a)
    md.append("## Claim (a): GRPO beats SFT on grounding\n")
    acc = method_table(runs, ("base", "sft", "curriculum"), "test", SPLITS + ("driving",), "acc50")
    miou = method_table(runs, ("base", "sft", "curriculum"), "test", SPLITS + ("driving",), "miou")
    head = [
        "method",
        *(f"{g} Acc@0.5" for g in SPLITS[:3]),
        "CODA test mIoU",
        "BDD100K test mIoU",
        "driving mIoU",
    ]
    rows = [
        [METHOD_NAMES[m], *(fmt_ms(*acc[m][g][:2]) for g in SPLITS[:3]),
         *(fmt_ms(*miou[m][g][:2]) for g in ("coda/test", "bdd100k/test", "driving"))]
        for m in ("base", "sft", "curriculum")
    ]  # fmt: skip
    md.append("Paper Table 4-1 layout (RefCOCO, Acc@0.5 in %), with the driving test splits (mIoU in %).\n")
    md.append(_md_table(head, rows) + "\n")
    _csv(out / "tables" / "claim_a.csv", head, rows)
    a = verdict["a"]
    md.append(
        "Verdict: " + "; ".join(f"{g}: GRPO {fmt_ms(*a[g]['grpo'])} vs SFT {fmt_ms(*a[g]['sft'])}, **{a[g]['verdict']}**"
                                for g in SPLITS[:3])
        + f"; driving mIoU: **{verdict['a_driving']}**.\n"
    )  # fmt: skip
    # ---- claim (b)
    md.append("## Claim (b): the curriculum beats random mixing, easy-only, hard-only and the full set\n")
    methods = ("sft", "random", "easy-only", "hard-only", "full", "curriculum", "oracle")
    groups = ("coda/test", "bdd100k/test", "driving", "driving/easy", "driving/medium", "driving/hard")
    mt = method_table(runs, methods, "test", groups, "miou")
    at = method_table(runs, methods, "test", ("coda/test", "bdd100k/test"), "acc50")
    head = ["method", "CODA Acc@0.5", "CODA mIoU", "BDD100K Acc@0.5", "BDD100K mIoU", "driving mIoU",
            "latent easy", "latent medium", "latent hard"]  # fmt: skip
    rows = [
        [METHOD_NAMES[m], fmt_ms(*at[m]["coda/test"][:2]), fmt_ms(*mt[m]["coda/test"][:2]),
         fmt_ms(*at[m]["bdd100k/test"][:2]), fmt_ms(*mt[m]["bdd100k/test"][:2]), fmt_ms(*mt[m]["driving"][:2]),
         *(fmt_ms(*mt[m][f"driving/{b}"][:2]) for b in ("easy", "medium", "hard"))]
        for m in methods
    ]  # fmt: skip
    md.append("Paper Table 4-3 layout: test splits, in %; the last three columns split the driving test "
              "samples by their latent difficulty (tertiles of the benchmark's truth, not of any score).\n")  # fmt: skip
    md.append(_md_table(head, rows) + "\n")
    _csv(out / "tables" / "claim_b.csv", head, rows)
    b = verdict["b"]
    md.append("Verdict (driving mIoU, curriculum vs each): " + "; ".join(
        f"{m}: {fmt_ms(*b[m]['curriculum'])} vs {fmt_ms(*b[m]['baseline'])}, **{b[m]['verdict']}**" for m in b) + ".\n")  # fmt: skip
    bo = verdict["b_oracle"]
    md.append(
        "Control: the same curriculum with its tiers cut from the benchmark's true difficulty instead of S_diff "
        "(same rows, same steps) — does ordering by real difficulty help where the scorer's ordering does not? "
        + "; ".join(
            f"vs {m}: {fmt_ms(*bo[m]['oracle'])} vs {fmt_ms(*bo[m]['other'])}, **{bo[m]['verdict']}**"
            for m in bo
        )
        + ".\n"
    )
    pgt = verdict["b_grad_var"]
    md.append("Policy-gradient variance over training (the variance across a step's micro-batches of their "
              "gradient estimates, `grad_var`; the paper: lower with the curriculum): " + "; ".join(
        f"curriculum {fmt_ms(*pgt[m]['curriculum'], pct=False)} vs {m} {fmt_ms(*pgt[m]['baseline'], pct=False)}, "
        f"**{pgt[m]['verdict']}**" for m in pgt) + ". Curves: `curves.png`.\n")  # fmt: skip
    md.append("![training curves](curves.png)\n")
    head = [
        "method",
        "reward (last 25%)",
        "rollout IoU (last 25%)",
        "gradient variance (mean)",
        "relative to grad norm^2",
        "reward std in group",
        "zero-spread groups",
    ]
    rows = []
    for m in methods[1:]:
        cs = [r["curve"] for r in runs.values() if r.get("method") == m and r.get("curve")]
        rows.append([METHOD_NAMES[m], *(fmt_ms(*mean_std([c.get(k) for c in cs]), pct=False)
                                        for k in ("reward_last", "iou_last", "grad_var", "grad_var_rel", "reward_std",
                                                  "zero_spread"))])  # fmt: skip
    md.append(_md_table(head, rows) + "\n")
    _csv(out / "tables" / "training.csv", head, rows)
    # ---- claim (c)
    md.append("## Claim (c): the multi-sample IoU difficulty tracks real difficulty and finds noisy labels\n")
    md.append(
        f"{val['n']} scored train samples, {val['n_corrupted']} with an injected corruption. Latent difficulty: "
        "the mean percentile rank of the generator's factors (see `pipelines/repro_data.py`). Spearman rho of "
        "each scorer with it, and the AUROC of each score for telling corrupted samples from clean ones.\n"
    )
    datasets = sorted({k.removeprefix("spearman_") for r in val["rows"] for k in r
                       if k.startswith("spearman_") and not k.startswith("spearman_r_") and k != "spearman_latent"})  # fmt: skip
    head = ["score", "rho (all)", *(f"rho {d}" for d in datasets), "noise AUROC"]
    rows = [[r["scorer"], _f(r.get("spearman_latent")), *(_f(r.get(f"spearman_{d}")) for d in datasets), _f(r["auroc_noise"])]
            for r in val["rows"]]  # fmt: skip
    md.append(_md_table(head, rows) + "\n")
    _csv(out / "tables" / "claim_c.csv", head, rows)
    facs = ("size", "occlusion", "truncation", "weather", "clutter", "expression")
    head = ["score", *facs]
    rows = [[r["scorer"], *(_f(r.get(f"spearman_r_{f}")) for f in facs)] for r in val["rows"][:2]]
    md.append("Spearman rho with each latent factor (percentile ranks):\n")
    md.append(_md_table(head, rows) + "\n")
    _csv(out / "tables" / "claim_c_factors.csv", head, rows)
    fl = val["flag"]
    md.append(
        f"The `label_noise` filter flagged {fl['flagged']} samples, {fl['true_positives']} of them corrupted "
        f"(precision {_f(fl['precision'])}, recall {_f(fl['recall'])}). Corrupted samples placed in the hard tier: "
        f"model {_f(val['corrupted_in_hard']['model'])}, heuristic {_f(val['corrupted_in_hard']['heuristic'])} "
        "(30% would be chance).\n"
    )
    md.append(
        f"What the scores could see: the starting model's answers on these samples have a mean IoU of "
        f"{_f(val['model_iou_mean'])}, and on {_f(100 * val['share_ever_right'], nd=1)}% of the samples at least one "
        f"of the G answers reaches IoU 0.5; the filters set aside "
        + (", ".join(f"{n} as {r}" for r, n in sorted(val["filtered"].items())) or "nothing")
        + ". Where every answer misses, IoU mean and variance cannot rank samples (they are all 0), which caps "
        "the correlation S_diff can reach with a weak starting model.\n"
    )
    # dose-response: the same scores from the base trained longer (only claim (c) uses these)
    extra = {label: validity(ws, truth, rid) for label, rid in curation.get("extra_score_runs", {}).items()}
    if extra:
        head = ["scorer", "mean IoU of its answers", "share with an answer >= 0.5", "rho S_diff vs latent",
                "S_diff noise AUROC", "noise-evidence AUROC", "label_noise flags (precision)"]  # fmt: skip
        rows = []
        for label, v in {"starting model (the curriculum's scorer)": val, **extra}.items():
            sd = next(r for r in v["rows"] if r["scorer"].startswith("model (S_diff)"))
            ev = next(r for r in v["rows"] if r["scorer"].startswith("model noise"))
            rows.append([label, _f(v["model_iou_mean"]), _f(v["share_ever_right"]), _f(sd["spearman_latent"]),
                         _f(sd["auroc_noise"]), _f(ev["auroc_noise"]),
                         f"{v['flag']['flagged']} ({_f(v['flag']['precision'])})"])  # fmt: skip
        md.append("Does the validity of S_diff grow with the scorer's competence? The same train samples scored by "
                  "the starting model trained longer on the same clean corpus (scoring only: every training run "
                  "above uses the starting model's tiers):\n")  # fmt: skip
        md.append(_md_table(head, rows) + "\n")
        _csv(out / "tables" / "claim_c_scorers.csv", head, rows)
    c = verdict["c"]
    md.append(
        f"Verdict: S_diff rho {_f(c['spearman'])} (target >= 0.5: **{'met' if c['spearman_target_met'] else 'missed'}**; "
        f"heuristic {_f(c['spearman_heuristic'])}: **{'better' if c['beats_heuristic_spearman'] else 'not better'}**); "
        f"best model noise AUROC {_f(c['auroc'])} (target >= 0.8: **{'met' if c['auroc_target_met'] else 'missed'}**; "
        f"heuristic {_f(c['auroc_heuristic'])}: **{'better' if c['beats_heuristic_auroc'] else 'not better'}**).\n"
    )
    # ---- sweeps
    md.append("## Ablations: the four hyper-parameter sweeps (val splits, seed 0, curriculum)\n")
    md.append("Paper Tables 4-4 to 4-7; the paper finds the moderate value best in each.\n")
    for knob, rows_ in sweeps.items():
        head = ["value", "RefCOCO val Acc@0.5", "CODA val mIoU", "BDD100K val mIoU", "driving val mIoU",
                "format", "reward (last 25%)", "gradient variance", "grad norm"]  # fmt: skip
        rows = [
            [f"{r['value']:g}" + (" (default)" if r.get("default") else ""), *(
                ("missing",) * 8 if r.get("missing") else (
                    _f(r["refcoco_val_acc50"], True), _f(r["coda_val_miou"], True), _f(r["bdd_val_miou"], True),
                    _f(r["driving_val_miou"], True), _f(r["format"], True), _f(r["reward_last"]), _f(r["grad_var"]),
                    _f(r["grad_norm"])))]
            for r in rows_
        ]  # fmt: skip
        present = [r for r in rows_ if not r.get("missing") and r["driving_val_miou"] is not None]
        best = max(present, key=lambda r: r["driving_val_miou"]) if present else None
        mid = rows_[len(rows_) // 2]["value"] if rows_ else None
        md.append(f"### {SWEEP_NAMES.get(knob, knob)}\n")
        md.append(_md_table(head, rows) + "\n")
        if best is not None:
            md.append(f"Best driving val mIoU at {best['value']:g}; the moderate value is {mid:g}: "
                      f"**{'agrees' if best['value'] == mid else 'does not reproduce'}**.\n")  # fmt: skip
        _csv(out / "tables" / f"sweep_{knob}.csv", head, rows)
    md.append("![sweeps](sweeps.png)\n")
    plot_curves(results, out / "curves.png")
    plot_sweeps(sweeps, out / "sweeps.png")
    failed = {k: v["error"] for k, v in results.items() if "error" in v}
    if failed:
        md.append("## Failed runs\n")
        md.append("\n".join(f"- {k}: {v}" for k, v in sorted(failed.items())) + "\n")
    md.append("## Cost\n")
    train_s = [r.get("train_s", 0.0) for r in results.values() if "train_s" in r]
    md.append(
        f"Wall time of the phases this report uses, summed over the {n_calls} invocation(s) that made it "
        "(`timings.json` in the work folder): "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in spent.items() if k in used)
        + f"; in all {elapsed_s / 60:.1f} min ({all_s / 60:.1f} min with report-only reruns and superseded "
        f"phases). {len(train_s)} runs, {sum(train_s) / 60:.1f} min of training summed over runs (each run one "
        f"process with one thread, {jobs} at a time).\n"
    )
    report = out / "report.md"
    payload = {
        "command": command, "elapsed_s": elapsed_s, "timings": timings, "settings": settings, "curation": curation,
        "validity": val, "validity_stronger_scorers": extra, "verdicts": verdict, "runs": runs, "sweeps": sweeps, "failed": failed,
    }  # fmt: skip
    write_file_atomic(
        out / "results.json", json.dumps(_finite(payload), indent=1, default=str, allow_nan=False) + "\n"
    )
    write_file_atomic(report, "\n".join(md))
    return report
