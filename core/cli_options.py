"""What every command line shares: the console, one-line errors, and the options several commands take."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from core.workspace import ENV

console = Console()
err = Console(stderr=True)

WorkspaceOpt = Annotated[
    Path,
    typer.Option("--workspace", "-w", envvar=ENV, help="Workspace folder (tables, database, runs)."),
]
EngineOpt = Annotated[str, typer.Option(help="transformers, or vllm (its own environment: make vllm-env).")]
TensorParallelOpt = Annotated[int, typer.Option(help="--engine vllm: GPUs that hold one copy of the model.")]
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


def fail(msg: str, code: int = 1):
    err.print(f"[red]error:[/red] {msg}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def os_error(e: OSError) -> str:
    """One line for a failed file operation (permission denied, disk full, ...): file and reason."""
    where = f"{e.filename}: " if e.filename else ""
    return f"{where}{e.strerror or str(e).splitlines()[0] or type(e).__name__}"


def job_main(app: typer.Typer, argv: list[str] | None = None) -> int:
    """Run a ``python -m`` job's typer app on ``argv`` (the process's arguments when None) and return
    its exit code instead of exiting, so that tests and other jobs can call it."""
    try:
        rc = app(args=argv, standalone_mode=False)
    except typer.TyperException as e:  # a bad option or argument: the one usage line (typer's click)
        if not hasattr(e, "show"):
            raise
        e.show()
        return int(getattr(e, "exit_code", 2))
    except typer.Abort:
        err.print("interrupted")
        return 130
    return rc if isinstance(rc, int) else 0
