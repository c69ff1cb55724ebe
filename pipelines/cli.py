"""`curate`, the installed command: the library's commands (``curate.cli``) and the two that need
the embedded demo data, ``sample`` and ``pipeline``. They live here, one layer up, because their
generator (``pipelines.synth``) and the sample run (``pipelines.curation``) are demos built on
the library, and the library imports nothing above itself."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from core.cli_options import WorkspaceOpt, console, fail
from core.errors import CurateError
from core.workspace import Workspace
from curate import cli as curate_cli
from pipelines import synth

app = typer.Typer(help=curate_cli.app.info.help, no_args_is_help=True, pretty_exceptions_enable=False)
app.registered_commands.extend(curate_cli.app.registered_commands)


@app.command()
def sample(
    out: Annotated[
        Path | None,
        typer.Option(
            help="Folder to write the embedded sample datasets to (default: <workspace>/sample_data)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Generator seed (the default reproduces the shipped bytes).")] = 0,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Generate the embedded synthetic driving datasets in every source format."""
    out = out or Workspace(workspace).root / "sample_data"  # where `make sample` and the pipeline put them
    try:
        entries = synth.write_all(out, seed=seed)
    except CurateError as e:
        fail(str(e))
    console.print(f"sample data in {out}; convert each dataset with:")
    for entry in entries.values():
        console.print("  " + synth.command(entry), highlight=False, soft_wrap=True)


@app.command()
def pipeline(
    workspace: WorkspaceOpt = Path("workspace"),
    data: Annotated[
        Path | None, typer.Option(help="Sample data folder (default: <workspace>/sample_data).")
    ] = None,
):
    """The whole curation pipeline on the embedded sample data (what `make curate` runs)."""
    from pipelines import curation  # every stage: torch, scipy, matplotlib

    try:
        curation.run(Workspace(workspace), data, console)
    except CurateError as e:
        fail(str(e))


if __name__ == "__main__":
    app()
