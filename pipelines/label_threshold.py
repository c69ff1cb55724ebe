"""The ``label_noise`` threshold, chosen on a generated world of its own, and what it was chosen by.

    python -m pipelines.label_threshold [--work build/label-threshold] [--out bench/results/label_noise.json]

1. world    ``curate sample``'s generator (``pipelines.synth.write_all``) at seed ``WORLD["seed"]``
            with ``WORLD["noise"]`` of the train boxes corrupted (shifted, rescaled or relabelled,
            ``pipelines.synth.common.corrupt``); the seed is neither the sample data's (0) nor the
            reproduction benchmark's (1), and the base model never trains on it (seeds < 10,000).
2. score    the embedded base model, G = 8, every converted sample of ``SCORED`` (``curate score``).
3. measure  per sample, ``label_quality`` (curate/label_quality.py) against the generator's truth
            (``pipelines.reproduce.data.sample_truth``: corrupted or clean, and how), beside S_diff
            and cleanlab's object-detection score on the same answers: AUROC overall and per kind.
4. choose   the threshold t of ``label_quality < t`` with the largest F1 of "corrupted", among those
            with precision >= ``MIN_PRECISION``; where none reaches it, the most precise t that flags
            at least ``MIN_FLAGGED_SHARE`` of the samples; written, with the sweep, to the JSON.

The chosen value is then fixed by hand as ``curate.tier.TierConfig.noise_quality`` (this script
never edits code; it says whether the default still matches). Generating and scoring are cached in
``--work``: a rerun only measures.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
import typer

from core.cli_options import job_main
from core.errors import CurateError
from core.workspace import Workspace, stored_label_quality, write_file_atomic
from curate.label_quality import cleanlab_scores, label_quality_frame
from curate.score import ScoreConfig, run_score
from curate.tier import TierConfig
from pipelines import synth
from pipelines.curation import convert_entries
from pipelines.reproduce.data import sample_truth
from pipelines.reproduce.metrics import auroc

WORLD: dict[str, Any] = {
    "seed": 7,
    "noise": 0.15,
    "sizes": {"refer": 120, "coda": 60, "bdd_train": 160, "bdd_val": 5, "cctsdb": 60},
}
# the datasets and splits that carry corruption (train), and CODA val: clean, and hard
CONVERTED = ("refcoco", "refcoco+", "refcocog", "coda", "bdd100k-train", "cctsdb")
SCORED = (
    ("refcoco", "train"),
    ("refcoco+", "train"),
    ("refcocog", "train"),
    ("bdd100k", "train"),
    ("cctsdb", "train"),
    ("coda", "val"),
)
MODEL = "base"
G = 8
MIN_PRECISION = 0.5
MIN_FLAGGED_SHARE = 0.01
KINDS = ("shift", "rescale", "swap", "lost")


# ----------------------------------------------------------------------------------------------
# 1-2. the world and its answers (cached)


def build(work: Path, log=print) -> tuple[Workspace, Path, list[str]]:
    """Generate, convert and score the world under ``work``; returns the workspace, the latent
    truth file and the score run ids. Every step is skipped when already done."""
    data = work / "data"
    entries = synth.write_all(data, seed=WORLD["seed"], noise=WORLD["noise"], **WORLD["sizes"])
    ws = Workspace(work / "workspace")
    if not ws.db_path.exists():
        for name, result in convert_entries(ws, {k: entries[k] for k in CONVERTED}):
            log(f"converted {name}: {result.samples.num_rows} samples")
    from core.models.backend import load_backend

    backend = load_backend(MODEL)
    runs = []
    for dataset, split in SCORED:
        cfg = ScoreConfig(model=MODEL, n_samples=G, dataset=dataset, split=split)
        out = run_score(ws, cfg, backend=backend)
        log(f"score run {out.run_id} ({dataset}/{split}): {out.n_scored} samples")
        runs.append(out.run_id)
    return ws, data / "latent.parquet", runs


def answers(ws: Workspace, runs: Sequence[str]) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(rollouts, samples) of the score runs: what label quality and cleanlab read. ``samples``
    carries each sample's annotation, S_diff and its stored label quality (null where the run was
    folded before it was kept) and, where tiered, its model tier's filter reason."""
    with ws.connect(read_only=True) as con:
        p = {"runs": list(runs)}
        rollouts = pl.from_arrow(
            con.sql(
                "SELECT sample_id, k, parsed_ok, boxes, mean_logprob, label_ok FROM rollouts "
                "WHERE list_contains($runs, run_id)",
                params=p,
            ).to_arrow_table()
        )
        lq = stored_label_quality(con, issue=False)
        samples = pl.from_arrow(
            con.sql(
                f"SELECT s.sample_id, s.dataset, s.task, s.category, s.boxes, sc.s_diff, sc.iou_mean, {lq}, "
                "t.filter_reason FROM samples s JOIN scores sc USING (sample_id) "
                "LEFT JOIN tiers t ON t.run_id = sc.run_id AND t.sample_id = sc.sample_id AND t.scorer = 'model' "
                "WHERE list_contains($runs, sc.run_id)",
                params=p,
            ).to_arrow_table()
        )
    return rollouts, samples


# ----------------------------------------------------------------------------------------------
# 3. measure: label quality, S_diff and cleanlab against the truth


def _kind(kind: str) -> pl.Expr:
    return pl.col("noise").fill_null("").str.split(",").list.contains(kind)


def _auroc_by_kind(df: pl.DataFrame, score: str) -> dict[str, float | None]:
    """AUROC of ``score`` (higher = likelier corrupted) for corrupted against clean, overall and
    for each corruption kind against the clean samples."""
    clean = df.filter(~pl.col("corrupted"))
    out = {"all": auroc(df[score], df["corrupted"])}
    for k in KINDS:
        sub = pl.concat([df.filter(_kind(k)), clean])
        out[k] = auroc(sub[score], sub["corrupted"])
    return out


def _flag_stats(df: pl.DataFrame, flag: str) -> dict[str, Any]:
    """Precision and recall of the boolean column ``flag`` for "corrupted", and recall per kind."""
    f, y = df[flag].fill_null(False), df["corrupted"]
    tp, n_flag, n_pos = int((f & y).sum()), int(f.sum()), int(y.sum())
    return {
        "flagged": n_flag,
        "true_positives": tp,
        "precision": tp / n_flag if n_flag else None,
        "recall": tp / n_pos if n_pos else None,
        "recall_by_kind": {
            k: (
                float(df.filter(_kind(k))[flag].fill_null(False).mean())
                if df.filter(_kind(k)).height
                else None
            )
            for k in KINDS
        },
    }


def noise_measures(
    rollouts: pl.DataFrame,
    samples: pl.DataFrame,
    truth: pl.DataFrame,
    noise_quality: float | None = None,
    with_cleanlab: bool = True,
    greedy_rollouts: pl.DataFrame | None = None,
) -> tuple[dict[str, Any], pl.DataFrame]:
    """How well label quality, S_diff and cleanlab (on the same answers) find the corrupted
    samples. ``rollouts`` / ``samples``: ``answers``; ``truth``: sample_id, corrupted, noise (as
    ``pipelines.reproduce.data.sample_truth`` gives). The filter is the tiers' ``label_noise``
    where the samples are tiered, else ``label_quality < noise_quality`` (default: the tier default).

    Returns (measures, per-sample frame). The measures' keys: n, n_corrupted,
    auroc_noise_label_quality / auroc_noise_s_diff / auroc_noise_cleanlab (each {"all", shift,
    rescale, swap, lost}), noise_filter_precision, noise_filter_recall, noise_filter (counts and
    recall per kind), cleanlab_find_label_issues (the same for its defaults), label_issue_by_kind
    (the suspected kind against the injected one, among the filter's flags); with
    ``greedy_rollouts`` (a greedy score run's one answer per sample) also auroc_noise_cleanlab_greedy
    and cleanlab_find_label_issues_greedy: cleanlab on that answer, confidence its exp(mean log-prob)."""
    noise_quality = TierConfig().noise_quality if noise_quality is None else noise_quality
    fresh = label_quality_frame(rollouts, samples)
    df = (
        samples.drop("label_quality")
        .join(fresh, on="sample_id", how="left")
        .join(truth.select("sample_id", "corrupted", "noise"), on="sample_id", how="inner")
    )
    tiered = bool(df["filter_reason"].is_not_null().any())
    df = df.with_columns(
        (1 - pl.col("label_quality")).alias("_lq_evidence"),
        (
            (pl.col("filter_reason") == "label_noise")
            if tiered
            else (pl.col("label_quality") < noise_quality)
        ).alias("flagged"),
    )
    out: dict[str, Any] = {
        "n": df.height,
        "n_corrupted": int(df["corrupted"].sum()),
        "n_by_kind": {k: int(df.filter(_kind(k)).height) for k in KINDS},
        "noise_quality": noise_quality,
        "filter": "tiers.filter_reason = 'label_noise'" if tiered else f"label_quality < {noise_quality:g}",
        "auroc_noise_label_quality": _auroc_by_kind(df, "_lq_evidence"),
        "auroc_noise_s_diff": _auroc_by_kind(df, "s_diff"),
    }
    stats = _flag_stats(df, "flagged")
    out["noise_filter_precision"], out["noise_filter_recall"] = stats["precision"], stats["recall"]
    out["noise_filter"] = stats
    issues = df.filter("flagged").with_columns(pl.col("noise").fill_null("clean"))
    out["label_issue_by_kind"] = {
        kind: {str(i): int(n) for i, n in g.group_by("label_issue").len().sort("label_issue").iter_rows()}
        for (kind,), g in issues.group_by("noise", maintain_order=True)
    }
    if with_cleanlab:
        base = df
        # (key suffix, answers, confidence, join): the G answers under both confidences, then the
        # greedy answer on the samples its run scored
        sides = [("", rollouts, "agreement", "left"), ("_logprob", rollouts, "logprob", "left")]
        if greedy_rollouts is not None and greedy_rollouts.height:
            sides.append(("_greedy", greedy_rollouts, "logprob", "inner"))
        for key, given, conf, how in sides:
            d = base.join(cleanlab_scores(given, samples, conf), on="sample_id", how=how).with_columns(
                (1 - pl.col("cleanlab_quality")).alias("_cl_evidence")
            )
            out[f"auroc_noise_cleanlab{key}"] = _auroc_by_kind(d, "_cl_evidence")
            out[f"cleanlab_find_label_issues{key}"] = _flag_stats(d, "cleanlab_issue")
            if key == "":
                df = d.drop("_cl_evidence")
    return out, df


# ----------------------------------------------------------------------------------------------
# 4. choose the threshold


def sweep(df: pl.DataFrame, thresholds: Sequence[float]) -> list[dict[str, Any]]:
    """Precision, recall and F1 of ``label_quality < t`` for "corrupted", for each t."""
    y = df["corrupted"].to_numpy()
    q = df["label_quality"].fill_null(1.0).to_numpy()
    rows = []
    for t in thresholds:
        f = q < t
        tp = int((f & y).sum())
        p = tp / int(f.sum()) if f.sum() else None
        r = tp / int(y.sum()) if y.sum() else None
        f1 = 2 * p * r / (p + r) if p and r else 0.0
        rows.append({"threshold": float(t), "flagged": int(f.sum()), "precision": p, "recall": r, "f1": f1})
    return rows


def choose(
    rows: list[dict[str, Any]],
    n: int,
    min_precision: float = MIN_PRECISION,
    min_share: float = MIN_FLAGGED_SHARE,
) -> dict[str, Any]:
    """The threshold of largest F1 among those with precision >= ``min_precision`` (ties: the
    lower threshold, fewer flags); without any, the most precise one among those that flag at
    least ``min_share`` of the ``n`` samples (a handful of flags says little about precision)."""
    ok = [r for r in rows if r["precision"] is not None and r["precision"] >= min_precision]
    if ok:
        best = max(ok, key=lambda r: (round(r["f1"], 12), -r["threshold"]))
        return {**best, "rule": f"largest F1 with precision >= {min_precision}"}
    some = [r for r in rows if r["precision"] is not None and r["flagged"] >= min_share * n]
    if not some:
        raise CurateError("no threshold flags any sample: nothing to choose from")
    best = max(some, key=lambda r: (r["precision"], -r["threshold"]))
    return {
        **best,
        "rule": f"no threshold reaches precision {min_precision}: the most precise one flagging >= "
        f"{min_share:.0%} of the samples",
    }


def run(work: Path, out: Path, log=print) -> dict[str, Any]:
    ws, latent, runs = build(work, log)
    truth = sample_truth(ws, _latent_for_truth(latent, work))
    rollouts, samples = answers(ws, runs)
    measures, df = noise_measures(
        rollouts, samples.with_columns(pl.lit(None, pl.String).alias("filter_reason")), truth
    )
    rows = sweep(df, np.round(np.arange(0.40, 1.0, 0.01), 2))
    chosen = choose(rows, df.height)
    # the measures at the chosen threshold (the filter as it will run)
    at, _ = noise_measures(
        rollouts,
        samples.with_columns(pl.lit(None, pl.String).alias("filter_reason")),
        truth,
        noise_quality=chosen["threshold"],
        with_cleanlab=False,
    )
    measures.update(
        {
            k: at[k]
            for k in (
                "noise_quality",
                "filter",
                "noise_filter_precision",
                "noise_filter_recall",
                "noise_filter",
                "label_issue_by_kind",
            )
        }
    )
    default = TierConfig().noise_quality
    result = {
        "benchmark": "label_noise",
        "command": "python -m pipelines.label_threshold",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()},
        "world": {
            **WORLD,
            "generator": "pipelines.synth.write_all (curate sample)",
            "scored": [f"{d}/{s}" for d, s in SCORED],
        },
        "model": MODEL,
        "G": G,
        "score_runs": runs,
        "min_precision": MIN_PRECISION,
        "chosen": chosen,
        "default_noise_quality": default,
        "default_matches": abs(default - chosen["threshold"]) < 1e-9,
        "measures": measures,
        "sweep": rows,
    }
    write_file_atomic(out, json.dumps(result, indent=2, sort_keys=True, default=str) + "\n")
    return result


def _latent_for_truth(latent: Path, work: Path) -> Path:
    """The generator's truth with CCTSDB's object ids as the converter writes them (``00000:0``
    for the generator's ``00000.xml#0``), so that ``sample_truth`` joins every dataset."""
    lat = pl.read_parquet(latent).with_columns(
        source_id=pl.when(pl.col("dataset") == "cctsdb")
        .then(pl.col("source_id").str.replace(r"\.xml#", ":"))
        .otherwise(pl.col("source_id"))
    )
    path = work / "latent-converted.parquet"
    lat.write_parquet(path)
    return path


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    work: Annotated[Path, typer.Option(help="the generated world and its score runs (cached)")] = Path(
        "build/label-threshold"
    ),
    out: Annotated[Path, typer.Option(help="the sweep and the chosen threshold")] = Path(
        "bench/results/label_noise.json"
    ),
) -> int:
    try:
        r = run(work, out)
    except CurateError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    m, c = r["measures"], r["chosen"]
    print(
        f"chosen noise_quality {c['threshold']:g} ({c['rule']}): precision {c['precision']:.3f}, recall {c['recall']:.3f}"
    )
    for key in ("auroc_noise_label_quality", "auroc_noise_s_diff", "auroc_noise_cleanlab"):
        print(key, json.dumps({k: None if v is None else round(v, 3) for k, v in m[key].items()}))
    if not r["default_matches"]:
        print(
            f"note: curate.tier.NOISE_QUALITY is {r['default_noise_quality']:g}; set it to {c['threshold']:g}"
        )
    print(f"wrote {out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return job_main(app, list(argv) if argv is not None else None)


if __name__ == "__main__":
    raise SystemExit(main())
