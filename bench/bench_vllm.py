"""Scoring throughput (samples/s at G = 8) of the two engines of `curate score`, in one run.

    .venv/bin/python -m bench.bench_vllm [--samples 16] [--repeats 2] [--quick]

The whole scoring path runs for each engine (``curate.score.score_chunk``: prompt building, image
processing, sampling, parsing, IoU, rows); only the backend differs:

    transformers  ``TransformersBackend`` (shared-prefix sampler, float32 on the CPU)
    vllm          ``VLLMBackend``: the vLLM worker of .venv-vllm (``make vllm-env``), in-process
                  engine, float32, eager mode, KV cache 1 GiB, per-request seeds

Cases: the embedded tiny model (16 image tokens) and a tiny InternVL built with a long image prompt
(>= 256 image tokens). Every answer decodes exactly ``--new-tokens`` tokens (EOS disabled) so both
engines do the same decoding work; timing is the best of ``--repeats`` after a warm-up chunk; the
engine's start (for vLLM: its worker, import and model load) is reported apart. The two engines
are loaded side by side and timed in alternation, so a load from elsewhere on a shared machine hits
both alike. Writes bench/results/vllm.json (vllm_quick.json with --quick). Without .venv-vllm it
says so and exits 0.

Read these numbers for what they are: a 1.5M-parameter model on a 2-core CPU is overhead-bound.
Each decoding step is a few milliseconds of arithmetic, so what is measured is each engine's fixed
cost per step (vLLM's scheduler, input preparation and sampler; transformers' Python loop), not
what vLLM is for (paged attention and continuous batching on a GPU, where a real model's prefill
and decode dominate). The GPU recipe in docs/vllm.md says what to run there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def run_case(name: str, path: Path, rows, args) -> list[dict]:
    """Both engines loaded side by side, timed in alternation (a shared machine's load hits both)."""
    from core.models.hf import TransformersBackend
    from core.models.vllm_engine import VLLMBackend
    from curate.score import ScoreConfig, score_chunk

    cfg = ScoreConfig(n_samples=args.g, max_new_tokens=args.new_tokens, batch_size=args.batch_size, seed=0)
    backends, start = {}, {}
    for engine in ("transformers", "vllm"):
        t0 = time.perf_counter()
        if engine == "vllm":
            backends[engine] = VLLMBackend(path, name=name, batch_size=args.batch_size)
        else:
            backends[engine] = TransformersBackend.from_pretrained(
                path, name=name, device="cpu", batch_size=args.batch_size
            )
        start[engine] = time.perf_counter() - t0
        backends[engine].eos_ids = ()  # every answer decodes the full --new-tokens: equal work
        score_chunk(rows[: args.batch_size], backends[engine], cfg, "warmup")
    best = {e: float("inf") for e in backends}
    for _ in range(args.repeats):
        for engine, backend in backends.items():
            t0 = time.perf_counter()
            table = score_chunk(rows, backend, cfg, "bench")
            best[engine] = min(best[engine], time.perf_counter() - t0)
            assert table.num_rows == len(rows) * args.g
    backends["vllm"].close()
    results = []
    for engine, s in best.items():
        r = dict(
            case=name,
            engine=engine,
            samples=len(rows),
            seconds=round(s, 3),
            samples_per_s=round(len(rows) / s, 2),
            answers_per_s=round(len(rows) * args.g / s, 1),
            start_s=round(start[engine], 1),
            vs_transformers=round(best["transformers"] / s, 2),
        )
        results.append(r)
        print(
            f"{name:12s} {engine:12s} {r['samples_per_s']:8.2f} samples/s ({s:.2f} s; start {start[engine]:.1f} s)",
            flush=True,
        )
    return results


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--new-tokens", type=int, default=24)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="8 samples, 1 repeat, the embedded model only")
    args = p.parse_args(argv)
    args.g = 8
    if args.quick:
        args.samples, args.repeats = 8, 1
    from core.models.backend import EMBEDDED_TINY
    from core.models.protocol import BackendError
    from core.models.tinymodel import build_tiny
    from core.models.vllm_engine import worker_python

    try:
        worker_python()
    except BackendError as e:
        print(f"bench_vllm skipped: {e}")
        return
    load_at_start = os.getloadavg()
    from bench.bench_score import coda_rows

    rows = coda_rows(args.samples, "bench-vllm-")
    results = run_case("embedded", EMBEDDED_TINY, rows, args)
    if not args.quick:
        long_path = build_tiny("internvl", Path(tempfile.mkdtemp(prefix="bench-long-")), long_prompt=True)
        results += run_case("long_prompt", long_path, rows, args)
    out = REPO / "bench" / "results" / ("vllm_quick.json" if args.quick else "vllm.json")
    load = os.getloadavg()
    out.write_text(
        json.dumps(
            dict(
                benchmark="vllm",
                command="python -m bench.bench_vllm" + (" --quick" if args.quick else ""),
                machine=dict(
                    cpu_count=os.cpu_count(),
                    platform=platform.platform(),
                    load_average_at_start=[round(x, 2) for x in load_at_start],
                    load_average_at_end=[round(x, 2) for x in load],
                ),
                settings=dict(
                    G=args.g,
                    new_tokens=args.new_tokens,
                    batch_size=args.batch_size,
                    samples=len(rows),
                    repeats=args.repeats,
                    dtype="float32",
                    vllm="in-process engine (VLLM_ENABLE_V1_MULTIPROCESSING=0), uni executor, enforce_eager, "
                    "KV cache 1 GiB, VLLM_CPU_OMP_THREADS_BIND=nobind",
                ),  # fmt: skip
                results=results,
                note="A 1.5M-parameter model on a 2-core CPU is overhead-bound: these numbers compare the "
                "engines' fixed cost per decoding step, not their GPU throughput on a real model.",
            ),
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
