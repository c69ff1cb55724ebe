"""`curate score`: G answers per sample, scored, with a progress bar; the run's summary."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from core.cli_options import (
    EngineOpt,
    TensorParallelOpt,
    WorkspaceOpt,
    console,
    fail,
    os_error,
)
from core.difficulty import DifficultyWeights
from core.errors import CurateError
from core.workspace import Workspace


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
    from curate.score import ScoreConfig, ScoreInterrupted, run_score, skip_line  # torch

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
    shown = _ScoreProgress(model)
    try:
        with shown.bar:
            out = run_score(
                Workspace(workspace), cfg, progress=shown.progress, on_start=shown.start, note=shown.note
            )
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


class _ScoreProgress:
    """The bar `curate score` shows: loading the model, then samples scored, their rate, time left."""

    def __init__(self, model: str):
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeRemainingColumn(),
            console=console,
            transient=True,
        )
        self.task = self.bar.add_task(f"loading {model}", total=None, rate="")
        self.t0 = 0.0

    def start(self, rid, n_total, n_mine, n_todo):
        from curate.score import dist_env

        rank, world = dist_env()
        share = f" (rank {rank} of {world}: {n_mine} of them)" if world > 1 else ""
        console.print(f"run {rid}: {n_total} samples{share}, {n_mine - n_todo} already scored")
        self.bar.update(self.task, description="scoring", total=n_todo, completed=0)
        self.t0 = time.perf_counter()

    def progress(self, done, total):
        rate = done / max(1e-9, time.perf_counter() - self.t0)
        self.bar.update(self.task, completed=done, rate=f"{rate:.1f} samples/s")

    def note(self, line):
        console.print(line, highlight=False, soft_wrap=True)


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
