"""What measuring the policy-gradient variance costs a GRPO step (``grad_var_every``, train/grpo.py).

    .venv/bin/python -m bench.bench_grad_var [--steps 6] [--rounds 2] [--model tiny]

Both sides run ``train_grpo`` in this one process on the same 16 driving train rows of the
embedded sample data, one torch thread, at the gate's budget (pipelines/reproduce/gate.py: 8
prompts x 8 answers a step in two micro-batches of 32, 40 new tokens at most): ``measured`` takes
every step's gradient as 8 per-prompt units (their own forward and backward each, issue 33 item
4), ``off`` as the two micro-batches with no measurement. Rounds alternate so that load on a
shared machine hits both alike. Reported: the median update time (``update_s``: loss, backward,
optimizer step) and whole step (rollout included) of each side, their ratios, and each run's CPU
seconds. Writes bench/results/grad_var.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from bench.bench_train_rollouts import RESULTS, manifest
from train.config import GRPOConfig
from train.grpo import train_grpo


def run_side(model: str, m: Path, runs: Path, measured: bool, steps: int, n: int) -> dict:
    cfg = GRPOConfig(
        model=model,
        manifests=(str(m),),
        runs_dir=str(runs / "ws" / "runs"),
        run_id=f"{'measured' if measured else 'off'}-{n}",
        max_steps=steps,
        batch_size=64,
        micro_batch_size=32,
        rollout_batch_size=64,
        group_size=8,
        max_new_tokens=40,
        lr=3e-4,
        checkpoint_every=1000,
        grad_var_every=1 if measured else 0,
        record_rollouts=False,
    )
    c0 = time.process_time()
    res = train_grpo(cfg, progress=False, log=lambda *_: None)
    rows = [json.loads(x) for x in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    return {
        "update_s": [r["update_s"] for r in rows],
        "step_s": [cfg.batch_size / r["samples_per_s"] for r in rows],
        "grad_var_n": [r["grad_var_n"] for r in rows],
        "cpu_s": time.process_time() - c0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--model", default="tiny")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict[str, list] = {"off": [], "measured": []}
    with tempfile.TemporaryDirectory() as tmp:
        m = manifest(Path(tmp))
        for n in range(a.rounds):
            for side in out:
                out[side].append(run_side(a.model, m, Path(tmp), side == "measured", a.steps, n))

    def med(side: str, key: str) -> float:  # the first step of each run (warm-up) left out
        return statistics.median([x for r in out[side] for x in r[key][1:]])

    result = {
        "benchmark": "grad_var",
        "command": "python -m bench.bench_grad_var " + " ".join(argv or []),
        "device": f"cpu ({platform.machine()}, 1 thread)",
        "torch": torch.__version__,
        "model": a.model,
        "steps": a.steps,
        "rounds": a.rounds,
        "estimates_per_step": out["measured"][0]["grad_var_n"][0],
        "update_s_off": med("off", "update_s"),
        "update_s_measured": med("measured", "update_s"),
        "update_ratio": med("measured", "update_s") / med("off", "update_s"),
        "step_s_off": med("off", "step_s"),
        "step_s_measured": med("measured", "step_s"),
        "step_ratio": med("measured", "step_s") / med("off", "step_s"),
        "cpu_s": {s: [r["cpu_s"] for r in runs] for s, runs in out.items()},
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "grad_var.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "cpu_s"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
