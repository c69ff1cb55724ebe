"""`curate tier` and `curate noise`: difficulty tiers and flags of score runs, the likeliest label errors."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import polars as pl
import typer
from rich.table import Table

from core.cli_options import (
    ModelOpt,
    RunIdsOpt,
    WorkspaceOpt,
    console,
    fail,
    os_error,
)
from core.errors import CurateError
from core.workspace import Workspace, write_file_atomic


def tier(
    run_id: RunIdsOpt = None,
    model: ModelOpt = None,
    easy: Annotated[float, typer.Option(help="Share of the easiest kept samples tiered easy.")] = 0.4,
    hard: Annotated[float, typer.Option(help="Share of the hardest kept samples tiered hard.")] = 0.3,
    by: Annotated[
        str, typer.Option(help="model (S_diff) or heuristic (size, occlusion, wording).")
    ] = "model",
    per_dataset: Annotated[
        bool, typer.Option("--per-dataset/--pooled", help="Quantiles per dataset, or over all samples.")
    ] = True,
    iou_weight: Annotated[
        float, typer.Option(help="no_signal: the trainer's reward weight of IoU (train run --iou-weight).")
    ] = 1.0,
    format_weight: Annotated[
        float, typer.Option(help="no_signal: the trainer's reward weight of format (--format-weight).")
    ] = 1.0,
    right_iou: Annotated[
        float, typer.Option(help="no_signal_right: every answer's IoU at least this.")
    ] = 0.5,
    wrong_iou: Annotated[float, typer.Option(help="no_signal_wrong: every answer's IoU below this.")] = 0.5,
    drop_all_wrong: Annotated[
        bool,
        typer.Option(
            "--drop-all-wrong/--keep-all-wrong",
            help="Flag (no_signal_wrong) samples no answer gets right, without signal (default: kept).",
        ),
    ] = False,
    noise_quality: Annotated[
        float | None,
        typer.Option(
            help="label_noise: label quality (scores.label_quality) below this "
            "(default: curate.tier.NOISE_QUALITY, chosen by pipelines.label_threshold)."
        ),
    ] = None,
    noise_agree: Annotated[
        float,
        typer.Option(
            help="label_noise, for score runs without label quality: mean pairwise IoU between the answers at least this."
        ),
    ] = 0.7,
    noise_conf: Annotated[
        float, typer.Option(help="label_noise: mean answer probability exp(mean log-prob) at least this.")
    ] = 0.6,
    noise_miss: Annotated[float, typer.Option(help="label_noise: every answer's IoU below this.")] = 0.3,
    noise_min_parsed: Annotated[
        float, typer.Option(help="label_noise: share of answers that parsed, at least this.")
    ] = 0.75,
    w_size: Annotated[float, typer.Option(help="Heuristic weight of (small) object size.")] = 1.0,
    w_occlusion: Annotated[float, typer.Option(help="Heuristic weight of occlusion.")] = 1.0,
    w_expression: Annotated[float, typer.Option(help="Heuristic weight of expression complexity.")] = 1.0,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Tier score runs easy/medium/hard and flag samples without signal or with suspect labels."""
    from curate.tier import HeuristicWeights, TierConfig, run_tiers  # scipy

    try:
        cfg = TierConfig(
            easy=easy,
            hard=hard,
            per_dataset=per_dataset,
            by=by,
            iou_weight=iou_weight,
            format_weight=format_weight,
            right_iou=right_iou,
            wrong_iou=wrong_iou,
            drop_all_wrong=drop_all_wrong,
            noise_agree=noise_agree,
            noise_conf=noise_conf,
            noise_miss=noise_miss,
            noise_min_parsed=noise_min_parsed,
            heuristic=HeuristicWeights(w_size, w_occlusion, w_expression),
            **({} if noise_quality is None else {"noise_quality": noise_quality}),
        )
        sel, outs = run_tiers(Workspace(workspace), cfg, run_id or (), model)
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    console.print(sel.line(), highlight=False, soft_wrap=True)
    for out in outs:
        print_tier_summary(out)


def print_tier_summary(out) -> None:
    s = out.summary
    t = Table(title=f"tiers by {s['by']} of run {out.run_id} (kept samples per tier)", title_justify="left")
    for c in ("dataset", "easy", "medium", "hard", "flagged", "spearman"):
        t.add_column(c, justify="left" if c == "dataset" else "right")
    for name, d in s["per_dataset"].items():
        rho = s["spearman_per_dataset"].get(name)
        t.add_row(name, *(str(d[k]) for k in ("easy", "medium", "hard", "flagged")), _num(rho))
    console.print(t)
    reasons = ", ".join(f"{r} {n}" for r, n in s["flagged_by_reason"].items()) or "none"
    console.print(
        f"{s['n_in']} samples: {s['n_kept']} kept, {s['n_flagged']} flagged ({reasons}); "
        f"model vs heuristic difficulty Spearman {_num(s['spearman'])}"
        + ("" if out.changed else " (unchanged: nothing written)")
    )
    if s.get("all_wrong_kept_by_tier"):
        kept = s["all_wrong_kept_by_tier"]
        console.print(
            f"{sum(kept.values())} samples no answer gets right are kept ("
            + ", ".join(f"{t} {n}" for t, n in kept.items())
            + "); --drop-all-wrong flags them"
        )
    if s["n_missing_samples"]:
        console.print(f"note: {s['n_missing_samples']} scored samples no longer exist in samples")


def _num(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _noise_rows(df: pl.DataFrame, cols: list[str], limit: int) -> Table:
    """`curate noise`'s table: the ``limit`` lowest label qualities, ``cols`` of each."""
    t = Table(title=f"lowest label quality ({min(limit, df.height)} of {df.height})", title_justify="left")
    for c in cols:
        t.add_column(
            c,
            justify="right" if c in ("iou_mean", "s_diff") or c.endswith("_quality") else "left",
            no_wrap=c == "sample_id",  # the id `curate show` takes, whole
            max_width=32 if c == "prompt_text" else None,
        )
    for r in df.head(limit).iter_rows(named=True):
        t.add_row(
            *(_num(r[c]) if isinstance(r[c], float) else "" if r[c] is None else str(r[c]) for c in cols)
        )
    return t


def _noise_counts(df: pl.DataFrame, pairs: list[str], threshold: float, greedy_run: str | None) -> str:
    """`curate noise`'s last line: how many samples the threshold flags, by kind, and beside them
    cleanlab's ``find_label_issues`` on each of ``pairs`` (its G-answer and greedy verdicts)."""
    flagged = df.filter(pl.col("label_quality") < threshold)
    kinds = ", ".join(
        f"{k} {n}" for k, n in flagged.group_by("label_issue").len().sort("label_issue").iter_rows()
    )
    line = f"label_quality < {threshold:g}: {flagged.height} of {df.height} ({kinds or 'none'})"
    for p in pairs:
        issue = df[f"{p}_issue"].fill_null(False)
        both = int((issue & (df["label_quality"] < threshold)).sum())
        rho = df.select(pl.corr("label_quality", f"{p}_quality", method="spearman")).item()
        what, vs = (
            ("cleanlab", "of the two scores")
            if p == "cleanlab"
            else (f"cleanlab on greedy run {greedy_run} (confidence logprob)", "with label_quality")
        )
        line += f"; {what} find_label_issues: {int(issue.sum())}, both {both}; Spearman {vs} {_num(rho)}"
        if p == "cleanlab_greedy" and df[f"{p}_quality"].null_count():
            line += f" ({df[f'{p}_quality'].null_count()} of {df.height} samples not in that run: null)"
    return line


def noise(
    run_id: RunIdsOpt = None,
    model: ModelOpt = None,
    cleanlab: Annotated[
        bool,
        typer.Option(
            "--cleanlab/--no-cleanlab",
            help="Also cleanlab's object-detection label quality and find_label_issues on the same answers "
            "(pip install '.\\[noise]').",
        ),
    ] = False,
    confidence: Annotated[
        str,
        typer.Option(help="cleanlab: a box's confidence, agreement (share of the G answers) or logprob."),
    ] = "agreement",
    greedy_run: Annotated[
        str | None,
        typer.Option(
            help="With --cleanlab: also cleanlab's verdict from this greedy score run's one answer per sample "
            "(curate score --samples 1 --temperature 0 --run-id ID), confidence logprob (exp(mean log-prob); "
            "with one answer, agreement is always 1); name the G-answer run with --run-id."
        ),
    ] = None,
    limit: Annotated[int, typer.Option(help="Rows to print (lowest label quality first).")] = 20,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Write every row to this .csv or .parquet file.")
    ] = None,
    noise_quality: Annotated[
        float | None,
        typer.Option(help="Count label_quality below this (default: curate.tier.NOISE_QUALITY)."),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Likeliest label errors from the G answers: label quality and the suspected kind per sample
    (and cleanlab's verdict on the same answers)."""
    import io

    from rich.markup import escape

    from curate.label_quality import noise_table  # scipy
    from curate.tier import NOISE_QUALITY

    if out is not None and out.suffix not in (".csv", ".parquet"):
        fail(f"--out {out}: a .csv or .parquet file")
    if greedy_run is not None and not cleanlab:
        fail(f"--greedy-run {escape(greedy_run)}: needs --cleanlab (the greedy answer is scored by cleanlab)")
    threshold = NOISE_QUALITY if noise_quality is None else noise_quality
    try:
        sel, df = noise_table(Workspace(workspace), run_id or (), model, cleanlab, confidence, greedy_run)
    except CurateError as e:
        fail(escape(str(e)))  # "pip install '.[noise]'" is not rich markup
    console.print(sel.line(), highlight=False, soft_wrap=True)
    cols = [
        "dataset",
        "sample_id",
        "task",
        "prompt_text",
        "label_quality",
        "label_issue",
        "iou_mean",
        "s_diff",
    ]
    pairs = ["cleanlab"] if cleanlab else []  # cleanlab's (quality, issue) columns: X_quality, X_issue
    if greedy_run is not None:
        pairs.append("cleanlab_greedy")
    cols += [f"{p}_{c}" for p in pairs for c in ("quality", "issue")]
    console.print(_noise_rows(df, cols, limit))
    console.print(_noise_counts(df, pairs, threshold, greedy_run), highlight=False, soft_wrap=True)
    if out is not None:
        buf = io.BytesIO()
        df.write_csv(buf) if out.suffix == ".csv" else df.write_parquet(buf)
        try:
            write_file_atomic(out, buf.getvalue())
        except OSError as e:
            fail(os_error(e))
        console.print(f"wrote {df.height} rows to {out}", highlight=False)
