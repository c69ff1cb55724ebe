"""What recording every trained group costs a GRPO step (``record_rollouts``, train/online.py).

    .venv/bin/python -m bench.bench_train_rollouts [--steps 12] [--rounds 3] [--model tiny]

Both sides run ``train_grpo`` in this one process on the same 16 driving train rows of the
embedded sample data (12 BDD100K + 4 CODA), the same model, one torch thread, 4 prompts x 8
answers a step in one micro-batch, 40 new tokens at most: ``record`` writes each step's
train_rollouts / state / events parts (fsync'd, atomic) and updates the online state; ``off`` does
neither. Rounds alternate (off, record, off, ...) so that load on a shared machine hits both alike.
A step's time is metrics.jsonl's (batch / samples_per_s: rollout, record, loss and optimizer
step). Both sides train on the same answers (recording changes nothing else), so on a quiet machine
their steps compare directly; on a loaded one the wall-clock steps swing by 2x, so the bench also
reports each run's CPU seconds (one thread) and the time spent inside ``Recorder.step`` itself,
which is what the target is judged on. The fold into DuckDB runs once per checkpoint (every 500
steps by default), outside the step, and is timed on its own. The embedded tiny model's step is the short one, so this is the
largest relative cost a model of this project sees.

Writes bench/results/train_rollouts.json. Target: the median step with recording < 5% slower.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import torch
from rich.console import Console

import data_schemas as ds
from core.workspace import Workspace
from pipelines import curation
from train import online
from train.config import GRPOConfig
from train.data import from_workspace
from train.grpo import train_grpo

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"


def manifest(tmp: Path) -> Path:
    ws = Workspace(tmp / "ws")
    curation.run(ws, None, Console(file=open(os.devnull, "w")), through="convert")
    rows = from_workspace(ws, "bdd100k", "train")[:12] + from_workspace(ws, "coda", None)[:4]
    path = tmp / "m.parquet"
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST), path)
    return path


def run_side(model: str, m: Path, runs: Path, record: bool, steps: int, n: int) -> dict:
    folds: list[float] = []
    inside: list[tuple[float, float]] = []  # (wall, CPU) seconds in Recorder.step, per step
    fold, step = online.Recorder.fold, online.Recorder.step

    def timed_fold(self, *a, **kw):
        t = time.perf_counter()
        try:
            return fold(self, *a, **kw)
        finally:
            folds.append(time.perf_counter() - t)

    def timed_step(self, *a, **kw):
        t, c = time.perf_counter(), time.process_time()
        try:
            return step(self, *a, **kw)
        finally:
            inside.append((time.perf_counter() - t, time.process_time() - c))

    cfg = GRPOConfig(
        model=model,
        manifests=(str(m),),
        runs_dir=str(runs / "ws" / "runs"),
        run_id=f"{'record' if record else 'off'}-{n}",
        max_steps=steps,
        batch_size=32,
        micro_batch_size=32,
        group_size=8,
        max_new_tokens=40,
        lr=3e-4,
        checkpoint_every=1000,
        grad_var_every=0,
        record_rollouts=record,
    )
    online.Recorder.fold, online.Recorder.step = timed_fold, timed_step
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        res = train_grpo(cfg, progress=False, log=lambda *_: None)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        online.Recorder.fold, online.Recorder.step = fold, step
    rows = [json.loads(x) for x in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    return {
        "step_s": [cfg.batch_size / r["samples_per_s"] for r in rows],
        "wall_s": wall,
        "cpu_s": cpu,
        "record_wall_s": [w for w, _ in inside] if record else [],
        "record_cpu_s": [c for _, c in inside] if record else [],
        "fold_s": [f for f in folds if record],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--model", default="tiny")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict[str, list] = {"off": [], "record": []}
    with tempfile.TemporaryDirectory() as tmp:
        m = manifest(Path(tmp))
        for n in range(a.rounds):
            for side in ("off", "record"):
                out[side].append(run_side(a.model, m, Path(tmp), side == "record", a.steps, n))
    med = {s: statistics.median([x for r in runs for x in r["step_s"][1:]]) for s, runs in out.items()}
    mean = {s: statistics.mean([x for r in runs for x in r["step_s"][1:]]) for s, runs in out.items()}
    slower = med["record"] / med["off"] - 1
    folds = [f for r in out["record"] for f in r["fold_s"]]
    # the robust numbers on a loaded machine: CPU seconds (one thread) of each whole run, and the
    # time spent inside the recorder itself, each against the step
    cpu = {s: statistics.median([r["cpu_s"] for r in runs]) for s, runs in out.items()}
    cpu_slower = cpu["record"] / cpu["off"] - 1
    rec_wall = statistics.mean([x for r in out["record"] for x in r["record_wall_s"]])
    rec_cpu = statistics.mean([x for r in out["record"] for x in r["record_cpu_s"]])
    rec_median = statistics.median([x for r in out["record"] for x in r["record_wall_s"]])
    share = rec_wall / med["off"]
    result = {
        "benchmark": "train_rollouts",
        "command": "python -m bench.bench_train_rollouts " + " ".join(argv or []),
        "device": f"cpu ({platform.machine()}, 1 thread)",
        "torch": torch.__version__,
        "model": a.model,
        "steps_per_round": a.steps,
        "rounds": a.rounds,
        "step_s_median": {s: round(v, 4) for s, v in med.items()},
        "step_s_mean": {s: round(v, 4) for s, v in mean.items()},
        "slower_median": round(slower, 4),
        "run_cpu_s_median": {s: round(v, 2) for s, v in cpu.items()},
        "slower_cpu": round(cpu_slower, 4),
        # mean: with the fsync of the parts at each checkpoint step (here the last); median: a plain step
        "record_s_per_step": {
            "wall": round(rec_wall, 4),
            "cpu": round(rec_cpu, 4),
            "wall_median": round(rec_median, 4),
        },
        "record_share_of_step": round(share, 4),
        "target": "< 0.05 (record_share_of_step: the recorder's own time over the median step)",
        "met": share < 0.05,
        "fold_s_mean": round(statistics.mean(folds), 3) if folds else None,
        "runs": out,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "train_rollouts.json").write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"step median: off {med['off']:.4f} s, record {med['record']:.4f} s ({100 * slower:+.1f}%); "
        f"run CPU: off {cpu['off']:.1f} s, record {cpu['record']:.1f} s ({100 * cpu_slower:+.1f}%); "
        f"inside the recorder {rec_wall * 1000:.1f} ms a step = {100 * share:.2f}% of the median step "
        f"(target < 5%: {'met' if share < 0.05 else 'NOT met'}); fold {result['fold_s_mean']} s per checkpoint"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
