"""``python -m pipelines.synth OUT [--seed N] [--record-hashes]``: write the sample data, print the
``curate convert`` line for each dataset."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from core.cli_options import job_main
from pipelines.synth import SynthError, record_hashes, write_all
from pipelines.synth import command as command_line

app = typer.Typer(add_completion=False, help=__doc__)


@app.command()
def command(
    out: Annotated[Path, typer.Argument(help="folder to write the sample datasets to")],
    seed: Annotated[int, typer.Option(help="generator seed (0 reproduces the recorded bytes)")] = 0,
    noise: Annotated[float, typer.Option(help="share of train boxes corrupted")] = 0.05,
    record: Annotated[
        bool, typer.Option("--record-hashes", help="store the output's hashes in pipelines/synth_hashes.json")
    ] = False,
) -> int:
    try:
        paths = write_all(out, seed=seed, noise=noise)
        if record:
            print(f"recorded {record_hashes(out)}")
    except SynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for entry in paths.values():
        print(command_line(entry))
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
