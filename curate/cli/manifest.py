"""`curate manifest`: the stage files and plan.json the trainer reads, and their summary."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from core import views
from core.cli_options import (
    ModelOpt,
    RunIdsOpt,
    WorkspaceOpt,
    console,
    fail,
    os_error,
)
from core.errors import CurateError
from core.workspace import Workspace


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
    t = Table(title=f"{p.schedule} plan in {out.out_dir}", title_justify="left")
    for c in ("file", "steps", "rows", "easy", "medium", "hard", "datasets"):
        t.add_column(c, justify="right" if c in ("rows", "easy", "medium", "hard") else "left")
    for s in p.stages:
        t.add_row(
            s.file,
            f"{s.steps[0]}-{s.steps[1]}",
            str(s.rows),
            *(str(s.rows_by_tier.get(k, 0)) for k in ("easy", "medium", "hard")),
            ", ".join(f"{k} {v}" for k, v in s.rows_by_dataset.items()),
        )
    console.print(t)
    runs = views.describe(views.Slice(**x) for x in p.source.get("selection", []))
    console.print(f"score runs: {runs}; tiers by {p.params.by}", highlight=False, soft_wrap=True)
    if p.filtered_out:
        console.print("left out (flagged): " + ", ".join(f"{r} {n}" for r, n in p.filtered_out.items()))
    for n in p.notes:
        console.print(f"note: {n}", highlight=False)
    console.print("written: " + (", ".join(out.changed) if out.changed else "nothing (unchanged)"))
