"""Does ``torch.compile`` make a GRPO step cheaper here? Decoding and the policy forward + backward,
eager against compiled, in one process.

    .venv/bin/python -m bench.bench_compile [--model base-refer] [--rounds 5]

The two parts of a GRPO step that cost most (``bench.bench_grpo_step``): ``sample`` (G = 8 answers
for each of 8 prompts at temperature 0.7, up to 32 new tokens) and ``prefix_logprobs`` with its
backward (the policy's update pass) over those answers. Each is timed with the model as loaded and
with ``model.forward`` wrapped in ``torch.compile(dynamic=True)`` (the decode loop's shapes change
every token and every ended row), alternating rounds so that load on a shared machine hits both
alike; the compile time (the first call) is reported apart. Random 640 x 480 images stand in for
frames: the work does not depend on the pixels. One torch thread.

Writes bench/results/compile.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from core.models.backend import embedded_folder
from core.models.hf import TransformersBackend
from core.models.protocol import Request
from core.models.sampling import prefix_logprobs, sample
from core.workspace import write_file_atomic

RESULTS = Path(__file__).resolve().parent.parent / "bench" / "results"
PROMPTS, G, TEMPERATURE, MAX_NEW = 8, 8, 0.7, 32


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="base-refer", help="an embedded model")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    be = TransformersBackend.from_pretrained(str(embedded_folder(a.model)), batch_size=PROMPTS)
    rng = np.random.default_rng(0)
    frames = [Image.fromarray(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)) for _ in range(PROMPTS)]
    reqs = [Request(im, 640, 480, "rec", f"the car number {i}", "car") for i, im in enumerate(frames)]
    inputs, _ = be.prepare(reqs)
    eager = be.model
    compiled = copy.deepcopy(eager)
    compiled.forward = torch.compile(compiled.forward, dynamic=True)

    def decode(model):
        gens = [torch.Generator().manual_seed(i) for i in range(PROMPTS)]
        kw = dict(eos_token_ids=be.eos_ids, suppress_token_ids=be.suppress_ids, pad_token_id=be.pad_id)
        return sample(model, inputs, G, max_new_tokens=MAX_NEW, temperature=TEMPERATURE, generator=gens, **kw)

    roll = decode(eager)

    def update(model):
        model.zero_grad(set_to_none=True)
        lp = prefix_logprobs(model, inputs, roll.tokens, roll.mask, G, temperature=TEMPERATURE)
        lp.sum().backward()
        return lp.detach()

    parts = {"decode": decode, "policy forward + backward": update}
    out = {}
    for name, fn in parts.items():
        eager.train(name != "decode")
        compiled.train(name != "decode")
        compile_s, _ = _timed(lambda fn=fn: fn(compiled))
        times = {"eager": [], "compiled": []}
        for _ in range(a.rounds):
            for side, model in (("eager", eager), ("compiled", compiled)):
                times[side].append(_timed(lambda fn=fn, model=model: fn(model))[0])
        med = {k: statistics.median(v) for k, v in times.items()}
        out[name] = {
            "first_compiled_call_s": round(compile_s, 1),
            "median_s": {k: round(v, 3) for k, v in med.items()},
            "speedup_compiled_over_eager": round(med["eager"] / med["compiled"], 2),
            "rounds_s": {k: [round(x, 3) for x in v] for k, v in times.items()},
        }
        print(
            f"{name}: eager {med['eager']:.3f} s, compiled {med['compiled']:.3f} s "
            f"({med['eager'] / med['compiled']:.2f}x), first compiled call {compile_s:.0f} s",
            flush=True,
        )
    result = {
        "benchmark": "compile",
        "command": "python -m bench.bench_compile " + " ".join(argv or []),
        "model": a.model,
        "step": f"{PROMPTS} prompts x G = {G}, temperature {TEMPERATURE}, up to {MAX_NEW} new tokens",
        "answer_tokens": int(roll.mask.sum()),
        "torch": torch.__version__,
        "device": f"cpu ({platform.machine()}, 1 thread)",
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "parts": out,
    }
    path = a.out / "compile.json"
    write_file_atomic(path, json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
