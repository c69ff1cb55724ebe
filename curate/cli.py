"""`curate`: the command line around the pure curation stages. Each command parses, calls, writes.

The stages that load torch, scipy or matplotlib (score, tier, manifest, report) are imported in
their command, so that `curate sql` and `curate convert` start without them.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path
from typing import Annotated

import duckdb
import polars as pl
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from core import views
from core.cli_options import EngineOpt, TensorParallelOpt, WorkspaceOpt, console, fail, os_error
from core.difficulty import DifficultyWeights
from core.errors import CurateError
from core.workspace import Workspace, now, write_file_atomic
from curate import convert as conversion
from curate import gallery

app = typer.Typer(
    help="Curate driving-perception grounding data: convert, score, tier, manifest, query.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


# ----------------------------------------------------------------------------------------------
@app.command()
def convert(
    dataset: Annotated[
        str,
        typer.Argument(help="refcoco, refcoco+, refcocog, coda, bdd100k, cctsdb, vlmr1-jsonl, lmms-parquet"),
    ],
    root: Annotated[
        Path | None, typer.Option(help="Dataset root folder (layout per dataset: see docs/curation.md).")
    ] = None,
    ann: Annotated[
        Path | None,
        typer.Option(
            help="One annotation file (or folder) instead of a root: a COCO/CODA json, a BDD100K/Scalabel json "
            "or folder of per-video jsons, a CCTSDB TXT or VOC XML folder, VLM-R1 'a.jsonl:b.json', a parquet."
        ),
    ] = None,
    images: Annotated[Path | None, typer.Option(help="Image folder, if not the dataset's default.")] = None,
    split_by: Annotated[
        str | None, typer.Option("--split-by", help="refer split: unc, umd or google.")
    ] = None,
    split: Annotated[
        str | None, typer.Option(help="Split to convert (refer) or that the file holds.")
    ] = None,
    label_format: Annotated[
        str | None,
        typer.Option("--format", help="bdd100k --root: which labels to read: det_20, 2018 or box_track_20."),
    ] = None,
    check_images: Annotated[
        bool, typer.Option(help="Stat every image file; missing ones are rejected.")
    ] = True,
    image_size: Annotated[
        str | None,
        typer.Option(
            help="WxH for every image whose labels lack a size (BDD100K: 1280x720, CCTSDB TXT, ...)."
        ),
    ] = None,
    min_overlap: Annotated[
        float, typer.Option(help="Keep (clipped) a box crossing the border if this share lies inside.")
    ] = 0.5,
    min_side: Annotated[
        float, typer.Option(help="Reject boxes narrower or shorter than this (pixels, after clipping).")
    ] = 1.0,
    templated: Annotated[
        bool, typer.Option(help="Detection datasets: also emit templated rec samples.")
    ] = True,
    name: Annotated[
        str | None,
        typer.Option(
            help="Dataset name the rows land under (default: DATASET; a foreign COCO/Scalabel --ann file: its name)."
        ),
    ] = None,
    category_map: Annotated[
        Path | None,
        typer.Option(
            help="A JSON object or CSV of source,category: renames classes; the category ignore drops one."
        ),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Convert one dataset's annotation files to validated Parquet + DuckDB tables."""
    named = name is not None
    name = name or conversion.default_name(dataset, ann)
    try:
        cmap = conversion.load_category_map(category_map) if category_map is not None else None
    except CurateError as e:
        fail(str(e))
    opts = conversion.ConvertOptions(
        min_overlap=min_overlap,
        min_side=min_side,
        check_images=check_images,
        templated=templated,
        category_map=cmap,
    )
    extra: dict = {"workspace_images": Workspace(workspace).root / "images" / name}
    if label_format is not None:
        if dataset != "bdd100k":
            fail(f"--format picks BDD100K's label release; {dataset} has one format")
        extra["label_format"] = label_format
    if image_size:
        try:
            w, h = (float(v) for v in image_size.lower().split("x"))
        except ValueError:
            fail(f"--image-size {image_size!r}: expected WxH, e.g. 1280x720")
        extra["image_size"] = (w, h)
    started = now()
    try:
        with console.status(f"converting {dataset} ..."):
            result = conversion.convert(
                dataset,
                root,
                images=images,
                ann=ann,
                split=split,
                split_by=split_by,
                options=opts,
                extra=extra,
                name=name,
            )
            if not named and name != dataset:
                console.print(
                    f"dataset name: {name}, the file's own (--name NAME picks another)", highlight=False
                )
            for line in result.messages:
                console.print(line, highlight=False, soft_wrap=True)
            replaced = conversion.write(Workspace(workspace), result, opts, started)
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    print_counts(result)
    for line in replaced:
        console.print(line, highlight=False, soft_wrap=True)


def print_counts(result) -> None:
    t = Table(title=f"{result.dataset}: records in = out + rejected", title_justify="left")
    for c in ("kind", "in", "out", "rejected"):
        t.add_column(c, justify="right" if c != "kind" else "left")
    for kind, c in result.counts.items():
        t.add_row(kind, str(c["in"]), str(c["out"]), str(c["rejected"]))
    console.print(t)
    reasons = [(k, r, n) for k, rs in result.by_reason.items() for r, n in rs.items()]
    if reasons:
        rt = Table(title="rejected by reason", title_justify="left")
        for c in ("kind", "reason", "count"):
            rt.add_column(c, justify="right" if c == "count" else "left")
        for k, r, n in reasons:
            rt.add_row(k, r, str(n))
        console.print(rt)
    for note, n in result.notes.items():
        console.print(f"note: {note}: {n}")
    if result.unknown_categories:
        names = ", ".join(f"{c} ({n})" for c, n in result.unknown_categories.items())
        console.print(f"unknown categories (rejected): {names}", highlight=False, soft_wrap=True)
    by_task: dict[str, int] = {}
    for task in result.samples.column("task").to_pylist():
        by_task[task] = by_task.get(task, 0) + 1
    console.print(
        f"samples: {result.samples.num_rows} ({', '.join(f'{k} {v}' for k, v in sorted(by_task.items()))}) "
        f"over splits {', '.join(result.splits)}"
    )
    hint = conversion.empty_hint(result)
    if hint:
        console.print(hint, highlight=False, soft_wrap=True)


# ----------------------------------------------------------------------------------------------
@app.command()
def score(
    samples: Annotated[int, typer.Option("--samples", "-G", help="Answers sampled per sample (G).")] = 8,
    model: Annotated[
        str, typer.Option(help="'base' (embedded, default), 'tiny' (fast), 'fake', a folder or a hub id.")
    ] = "base",
    dataset: Annotated[str | None, typer.Option(help="Only this dataset.")] = None,
    split: Annotated[str | None, typer.Option(help="Only this split.")] = None,
    task: Annotated[str | None, typer.Option(help="Only this task (rec or ground).")] = None,
    limit: Annotated[int | None, typer.Option(help="Score the first N samples (by sample_id).")] = None,
    batch_size: Annotated[int, typer.Option(help="Samples per model call (each expands to G rows).")] = 8,
    temperature: Annotated[float, typer.Option(help="Sampling temperature (0 = greedy).")] = 1.0,
    top_p: Annotated[float, typer.Option(help="Nucleus sampling mass.")] = 1.0,
    seed: Annotated[int, typer.Option(help="Sampling seed: answers depend only on it and the sample.")] = 0,
    max_new_tokens: Annotated[
        int | None, typer.Option(help="Longest answer in tokens (default: a budget from the targets).")
    ] = None,
    run_id: Annotated[
        str | None, typer.Option(help="Run id (default: derived from model and settings).")
    ] = None,
    part_size: Annotated[int, typer.Option(help="Samples per durable Parquet part.")] = 64,
    w_iou: Annotated[float, typer.Option(help="S_diff weight of the miss 1 - mean IoU + w_var * V.")] = 0.75,
    w_var: Annotated[
        float, typer.Option(help="Coefficient of the IoU variance V inside the miss, 0 to 0.5.")
    ] = 0.5,
    w_sem: Annotated[float, typer.Option(help="S_diff weight of 1 - P_sem.")] = 0.25,
    difficulty: Annotated[
        str,
        typer.Option(
            help="S_diff function: paper (default), pass-rate or mean-iou (formulas in docs/curation.md)."
        ),
    ] = "paper",
    trust_remote_code: Annotated[bool, typer.Option(help="Allow the model repo's own code to run.")] = False,
    engine: EngineOpt = "transformers",
    tensor_parallel_size: TensorParallelOpt = 1,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Sample G answers per sample, score each (IoU, format), store difficulty (resumable)."""
    from curate.score import ScoreConfig, ScoreInterrupted, dist_env, run_score, skip_line  # torch

    try:
        cfg = ScoreConfig(
            model=model,
            n_samples=samples,
            temperature=temperature,
            top_p=top_p,
            seed=seed,
            batch_size=batch_size,
            max_new_tokens=max_new_tokens,
            dataset=dataset,
            split=split,
            task=task,
            limit=limit,
            run_id=run_id,
            part_size=part_size,
            weights=DifficultyWeights(w_iou, w_var, w_sem),
            difficulty=difficulty,
            trust_remote_code=trust_remote_code,
            engine=engine,
            tensor_parallel_size=tensor_parallel_size,
        )
    except ValueError as e:
        fail(str(e))
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeRemainingColumn(),
        console=console,
        transient=True,
    )
    state: dict = {"task": progress.add_task(f"loading {model}", total=None, rate="")}

    def on_start(rid, n_total, n_mine, n_todo):
        rank, world = dist_env()
        share = f" (rank {rank} of {world}: {n_mine} of them)" if world > 1 else ""
        console.print(f"run {rid}: {n_total} samples{share}, {n_mine - n_todo} already scored")
        progress.update(state["task"], description="scoring", total=n_todo, completed=0)
        state["t0"] = time.perf_counter()

    def on_progress(done, total):
        rate = done / max(1e-9, time.perf_counter() - state["t0"])
        progress.update(state["task"], completed=done, rate=f"{rate:.1f} samples/s")

    def note(line):
        console.print(line, highlight=False, soft_wrap=True)

    try:
        with progress:
            out = run_score(Workspace(workspace), cfg, progress=on_progress, on_start=on_start, note=note)
    except (CurateError, ValueError) as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    except ScoreInterrupted as e:  # Ctrl-C: the finished parts are kept
        typer.echo(f"interrupted: {e}", err=True)
        raise typer.Exit(130) from None
    except KeyboardInterrupt:
        typer.echo("interrupted before scoring started: nothing scored", err=True)
        raise typer.Exit(130) from None
    if out.already_finished:
        console.print(f"run {out.run_id} already finished: nothing to do", highlight=False)
        for g in out.summary.get("skips", []):
            console.print(skip_line(g), highlight=False, soft_wrap=True)
        return
    if out.summary:
        print_score_summary(out)


def print_score_summary(out) -> None:
    from curate.score import skip_line

    s = out.summary
    answers = f" ({s['rollouts']} answers)" if s["samples"] else ""
    console.print(
        f"run {out.run_id}: {s['samples']} samples scored{answers}, {s['skipped']} skipped", highlight=False
    )
    for g in s.get("skips", []):
        console.print(skip_line(g), highlight=False, soft_wrap=True)
    if not s["samples"]:
        return
    cut = s.get("truncated_share")
    console.print(
        f"format rate {s['format_rate']:.3f}   IoU mean {s['iou_mean']:.3f}   mean IoU variance {s['iou_var_mean']:.4f}"
        + ("" if cut is None else f"   cut at the token budget {cut:.3f}")
    )
    console.print("S_diff histogram (higher = harder):")
    top = max(n for _, n in s["s_diff_hist"]) or 1
    for lo, n in s["s_diff_hist"]:
        console.print(f"  {lo:.1f}-{lo + 0.1:.1f} {'#' * round(40 * n / top):<40s} {n}", highlight=False)


# ----------------------------------------------------------------------------------------------
@app.command()
def sql(
    query: Annotated[str | None, typer.Argument(help="SQL to run on the workspace database.")] = None,
    format: Annotated[str, typer.Option("--format", "-f", help="table, csv or json.")] = "table",
    cookbook: Annotated[
        bool,
        typer.Option(help="Print the SQL cookbook (markdown): each question, its SQL, its output here."),
    ] = False,
    run_id: Annotated[
        list[str] | None,
        typer.Option(
            help="Score run the difficulty view reads (repeatable; default: the rule every command prints)."
        ),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Run a read-only SQL query on workspace/curate.duckdb (or the cookbook's queries)."""
    if (query is None) == (not cookbook):
        fail("give a query or --cookbook (one of them)")
    if format not in ("table", "csv", "json"):
        fail(f"--format {format!r}: choose table, csv or json")
    try:
        with Workspace(workspace).connect(read_only=True) as con:
            runs_line = views.point_difficulty(con, run_id or ())
            if cookbook:
                sys.stdout.write(views.cookbook_markdown(con) + "\n")
                return
            try:
                rel = con.sql(query)
                if rel is None:
                    fail("query returned no result set")
                cols, rows = rel.columns, rel.fetchall()
            except duckdb.Error as e:
                fail(f"SQL: {sql_error(e)}")
    except CurateError as e:
        fail(str(e))
    if format == "json":
        sys.stdout.write(json.dumps([dict(zip(cols, r, strict=True)) for r in rows], default=str) + "\n")
    elif format == "csv":
        w = csv.writer(sys.stdout, lineterminator="\n")
        w.writerow(cols)
        w.writerows(rows)
    else:
        t = Table()
        for c in cols:
            t.add_column(c)
        for r in rows:
            t.add_row(*("" if v is None else str(v) for v in r))
        console.print(t)
        console.print(f"{len(rows)} rows")
    if runs_line and (run_id or "difficulty" in query.lower()):  # on stderr: csv / json stay parseable
        typer.echo(runs_line, err=True)


def sql_error(e: duckdb.Error) -> str:
    """DuckDB's message on one line with its hints (`Did you mean "samples"?`, `Candidate
    bindings: ...`); the `LINE 1: ...` echo of the query and its caret are left out."""
    lines = str(e).splitlines()
    cut = next((i for i, line in enumerate(lines) if line.startswith("LINE ")), len(lines))
    return " ".join(line.strip() for line in lines[:cut] if line.strip())


# ----------------------------------------------------------------------------------------------
# difficulty tiers, curriculum manifests, reports


# which score run each sample's row comes from: one rule (core.views.select_runs), these options
RunIdsOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--run-id",
        help="Score run to read (repeatable; default: per dataset/split the latest finished run of each model).",
    ),
]
ModelOpt = Annotated[
    str | None,
    typer.Option("--model", help="Only score runs of this model (when several models scored a split)."),
]


@app.command()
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


@app.command()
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
    threshold = NOISE_QUALITY if noise_quality is None else noise_quality
    try:
        sel, df = noise_table(Workspace(workspace), run_id or (), model, cleanlab, confidence)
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
    if cleanlab:
        cols += ["cleanlab_quality", "cleanlab_issue"]
    t = Table(title=f"lowest label quality ({min(limit, df.height)} of {df.height})", title_justify="left")
    for c in cols:
        t.add_column(
            c,
            justify="right" if c in ("label_quality", "iou_mean", "s_diff", "cleanlab_quality") else "left",
            no_wrap=c == "sample_id",  # the id `curate show` takes, whole
            max_width=32 if c == "prompt_text" else None,
        )
    for r in df.head(limit).iter_rows(named=True):
        t.add_row(
            *(_num(r[c]) if isinstance(r[c], float) else "" if r[c] is None else str(r[c]) for c in cols)
        )
    console.print(t)
    flagged = df.filter(pl.col("label_quality") < threshold)
    kinds = ", ".join(
        f"{k} {n}" for k, n in flagged.group_by("label_issue").len().sort("label_issue").iter_rows()
    )
    line = f"label_quality < {threshold:g}: {flagged.height} of {df.height} ({kinds or 'none'})"
    if cleanlab:
        both = int((df["cleanlab_issue"].fill_null(False) & (df["label_quality"] < threshold)).sum())
        rho = df.select(pl.corr("label_quality", "cleanlab_quality", method="spearman")).item()
        line += (
            f"; cleanlab find_label_issues: {int(df['cleanlab_issue'].fill_null(False).sum())}, both {both}; "
            f"Spearman of the two scores {_num(rho)}"
        )
    console.print(line, highlight=False)
    if out is not None:
        buf = io.BytesIO()
        df.write_csv(buf) if out.suffix == ".csv" else df.write_parquet(buf)
        try:
            write_file_atomic(out, buf.getvalue())
        except OSError as e:
            fail(os_error(e))
        console.print(f"wrote {df.height} rows to {out}", highlight=False)


@app.command()
def manifest(
    stages: Annotated[int, typer.Option(help="Curriculum stages (after the grounding stage 0).")] = 3,
    schedule: Annotated[
        str, typer.Option(help="curriculum, full, random, easy-only or hard-only (the paper's ablations).")
    ] = "curriculum",
    run_id: RunIdsOpt = None,
    model: ModelOpt = None,
    by: Annotated[str, typer.Option(help="Tiers by model or heuristic.")] = "model",
    total_steps: Annotated[int, typer.Option(help="Training steps the plan covers (T).")] = 5000,
    recompose_every: Annotated[int, typer.Option(help="Recompose the mix every K steps.")] = 500,
    grounding_steps: Annotated[
        int, typer.Option(help="Steps of the RefCOCO-family grounding stage 0 (0: none).")
    ] = 500,
    grounding: Annotated[
        str, typer.Option(help="Comma-separated grounding datasets.")
    ] = "refcoco,refcoco+,refcocog",
    datasets: Annotated[str, typer.Option(help="Comma-separated curriculum datasets.")] = "coda,bdd100k",
    primary: Annotated[str, typer.Option(help="Dataset whose share moves from START to END.")] = "coda",
    primary_share: Annotated[
        str, typer.Option(help="START:END share of the primary dataset over the curriculum.")
    ] = "0.6:0.8",
    m0: Annotated[
        float, typer.Option(help="Easy rows' share of the draws at the curriculum start, m(0), in [0, 1].")
    ] = 1.0,
    warmup: Annotated[
        float, typer.Option(help="w: easy rows take m0 (1 - t/(wT)) of the draws until wT (T: total steps).")
    ] = 0.5,
    split: Annotated[
        str | None, typer.Option(help="Take this split of every dataset (default: train, else the only one).")
    ] = None,
    include_filtered: Annotated[
        bool, typer.Option(help="Also put flagged samples (kept = false) in the manifests.")
    ] = False,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Write stage manifests (stage0..N.parquet) and plan.json for the trainer."""
    from curate.manifest import ManifestConfig, run_manifest  # scipy (through the tiers)

    try:
        a, b = (float(v) for v in primary_share.split(":"))
    except ValueError:
        fail(f"--primary-share {primary_share!r}: expected START:END, e.g. 0.6:0.8")
    try:
        cfg = ManifestConfig(
            schedule=schedule,
            stages=stages,
            run_ids=tuple(run_id or ()),
            model=model,
            by=by,
            total_steps=total_steps,
            recompose_every=recompose_every,
            grounding_steps=grounding_steps,
            grounding_datasets=_names(grounding),
            datasets=_names(datasets),
            primary=primary,
            primary_share=(a, b),
            m0=m0,
            warmup=warmup,
            split=split,
            include_filtered=include_filtered,
        )
        out = run_manifest(Workspace(workspace), cfg)
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    print_plan(out)


def _names(csv: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in csv.split(",") if n.strip())


def print_plan(out) -> None:
    p = out.plan
    t = Table(title=f"{p['schedule']} plan in {out.out_dir}", title_justify="left")
    for c in ("file", "steps", "rows", "easy", "medium", "hard", "datasets"):
        t.add_column(c, justify="right" if c in ("rows", "easy", "medium", "hard") else "left")
    for s in p["stages"]:
        tiers = s["rows_by_tier"]
        t.add_row(
            s["file"],
            f"{s['steps'][0]}-{s['steps'][1]}",
            str(s["rows"]),
            *(str(tiers.get(k, 0)) for k in ("easy", "medium", "hard")),
            ", ".join(f"{k} {v}" for k, v in s["rows_by_dataset"].items()),
        )
    console.print(t)
    runs = views.describe(views.Slice(**x) for x in p["source"].get("selection", []))
    console.print(f"score runs: {runs}; tiers by {p['params']['by']}", highlight=False, soft_wrap=True)
    if p["filtered_out"]:
        console.print("left out (flagged): " + ", ".join(f"{r} {n}" for r, n in p["filtered_out"].items()))
    for n in p["notes"]:
        console.print(f"note: {n}", highlight=False)
    console.print("written: " + (", ".join(out.changed) if out.changed else "nothing (unchanged)"))


@app.command()
def report(
    run_id: RunIdsOpt = None,
    model: ModelOpt = None,
    cards: Annotated[
        int,
        typer.Option(help="Gallery: at most this many sample cards a page, picked in SQL (0: no gallery)."),
    ] = 48,
    train_run: Annotated[
        str | None,
        typer.Option(
            help="A `train run` id: what its online difficulty changed (correlation, tier moves, deferral, "
            "quarantine, the samples that moved most), under workspace/reports/train/<id>/."
        ),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Difficulty pictures (PNG), the sample gallery and a one-page HTML under workspace/reports/."""
    from curate.report import run_report  # matplotlib

    if train_run is not None:
        from curate.train_report import run_train_report

        try:
            rep, folder = run_train_report(Workspace(workspace), train_run)
        except CurateError as e:
            fail(str(e))
        except OSError as e:
            fail(os_error(e))
        last = next((c for _, c in reversed(rep.correlation) if c is not None), None)
        console.print(
            f"run {rep.run_id} ({rep.curriculum}, {rep.steps} steps): spearman(online, offline) "
            f"{'-' if last is None else f'{last:.3f}'}, {sum(t['samples'] for t in rep.transitions)} tier moves, "
            f"{rep.deferrals} deferrals ({rep.rollouts_saved:.0f} answers saved), {len(rep.quarantine)} quarantined",
            highlight=False,
        )
        console.print(f"open {folder / 'index.html'}", highlight=False)
        return
    if cards < 0:
        fail(f"--cards {cards}: expected 0 or more")
    try:
        out = run_report(Workspace(workspace), tuple(run_id or ()), cards=cards, model=model)
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    console.print(out.selection.line(), highlight=False, soft_wrap=True)
    for f in out.files:
        console.print(f"{'written ' if f.name in out.changed else 'unchanged'} {f}", highlight=False)
    if out.gallery:
        g = out.gallery
        for f in g.pages:
            console.print(f"{'written ' if f.name in g.changed else 'unchanged'} {f}", highlight=False)
        drawn = sum(1 for n in g.changed if n.startswith("card-"))
        console.print(
            f"gallery: {g.n_cards} cards (at most {cards} a page), {drawn} images drawn, {len(g.removed)} removed",
            highlight=False,
        )
    console.print(f"open {out.out_dir / 'index.html'}", highlight=False)


@app.command()
def show(
    sample_id: Annotated[str, typer.Argument(help="The sample's id (as `curate sql` shows it).")],
    run_id: RunIdsOpt = None,
    model: ModelOpt = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="PNG to write (default: workspace/reports/sample-ID.png)."),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Draw one sample's card (image, ground truth, the G answers) as a PNG and print its numbers."""
    ws = Workspace(workspace)
    try:
        card, sel = gallery.load_card(ws, sample_id, run_id or (), model)
        path = out or ws.root / "reports" / f"sample-{sample_id.replace('/', '_').replace(':', '_')}.png"
        write_file_atomic(path, gallery.card_png(card))
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    t = Table(show_header=False, box=None)
    for label, value in gallery.numbers(card):
        t.add_row(label, value)
    for a in card.answers:
        t.add_row(f"answer {a.k}", gallery.answer_line(a))
    console.print(sel.line() if sel else "score runs: none scored its split", highlight=False, soft_wrap=True)
    console.print(t)
    console.print(f"written {path}", highlight=False)


if __name__ == "__main__":
    app()
