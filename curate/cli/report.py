"""`curate report` and `curate show`: the difficulty pictures, the gallery, one sample's card."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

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
from curate import cards, gallery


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
        write_file_atomic(path, cards.card_png(card))
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    t = Table(show_header=False, box=None)
    for label, value in cards.numbers(card):
        t.add_row(label, value)
    for a in card.answers:
        t.add_row(f"answer {a.k}", cards.answer_line(a))
    console.print(sel.line() if sel else "score runs: none scored its split", highlight=False, soft_wrap=True)
    console.print(t)
    console.print(f"written {path}", highlight=False)
