"""`make curate`'s score stage: one process with every idle core's threads, or one 1-thread process
per core under torchrun (``pipelines.curation.score_all``).

    .venv/bin/python -m bench.bench_curate_score [--share 0.25] [--rounds 2] [--model base]

Both sides score the same runs: ``SCORE_SUBSET`` (the five score runs of `make curate`), each
limited to ``--share`` of its samples, with the embedded model, G = 8, each from a fresh copy of
the converted sample workspace (nothing is found finished), model load included:

    threads    one process, ``torch.set_num_threads(cores)``
    processes  ``cores`` processes under torchrun, one thread each (what `make curate` does on an
               idle CPU-only machine)

Alternating rounds (threads, processes, threads, ...) so that load on a shared machine hits both
alike; the best of each side is kept. Both give the same scores (tests/test_pipeline.py). Writes
bench/results/curate_score.json.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import torch
import typer
from rich.console import Console

from core.cli_options import job_main
from core.workspace import Workspace, write_file_atomic
from pipelines import curation

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


def _one_side(converted: Workspace, tmp: Path, name: str, model: str, share: float, cores: int) -> float:
    ws = Workspace(tmp / name)
    if ws.root.exists():
        shutil.rmtree(ws.root)
    ws.root.mkdir(parents=True)
    shutil.copy2(converted.db_path, ws.db_path)
    configs, _ = curation.score_configs(model)
    configs = [replace(c, limit=max(1, round(c.limit * share))) for c in configs]
    quiet = Console(file=open(os.devnull, "w"))
    t0 = time.perf_counter()
    if name.startswith("threads"):
        torch.set_num_threads(cores)
        curation.score_all(ws, quiet, model, configs, 1)
    else:
        curation.score_all(ws, quiet, model, configs, cores)
    return time.perf_counter() - t0


@app.command()
def command(
    share: Annotated[float, typer.Option(help="share of each make curate score run's samples")] = 0.25,
    rounds: Annotated[int, typer.Option(help="alternating rounds per side")] = 2,
    model: Annotated[str, typer.Option(help="an embedded model: base or tiny")] = "base",
) -> int:
    cores = len(os.sched_getaffinity(0))
    seconds: dict[str, list[float]] = {"threads": [], "processes": []}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        converted = Workspace(tmp / "converted")
        curation.run(converted, None, Console(file=open(os.devnull, "w")), through="convert")
        for r in range(rounds):
            for side in ("threads", "processes"):
                seconds[side].append(_one_side(converted, tmp, f"{side}-{r}", model, share, cores))
                print(f"round {r + 1} {side}: {seconds[side][-1]:.1f} s", flush=True)
    best = {k: min(v) for k, v in seconds.items()}
    out = {
        "command": f".venv/bin/python -m bench.bench_curate_score --share {share:g} --rounds {rounds} --model {model}",
        "cores": cores,
        "load_average_at_end": os.getloadavg()[0],
        "seconds": seconds,
        "best": best,
        "speedup_processes_over_threads": best["threads"] / best["processes"],
        "machine": {"platform": platform.platform(), "torch": torch.__version__},
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_file_atomic(RESULTS / "curate_score.json", json.dumps(out, indent=1) + "\n")
    print(f"processes over threads: {out['speedup_processes_over_threads']:.2f}x (best of {rounds})")
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    raise SystemExit(main())
