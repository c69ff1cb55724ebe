"""How much does shared-prefix sampling save over transformers' own ways of drawing G answers?

    .venv/bin/python -m bench.bench_sampling [--device auto] [--repeats 3] [--quick]

For each tiny architecture (InternVL, Qwen2.5-VL) in its default build and its long-prompt build
(>= 256 image tokens), B prompts x G = 8 samples of exactly ``--new-tokens`` tokens each (EOS is
disabled so every method does the same decoding work) with three methods:

    separate   G calls of ``model.generate(do_sample=True)`` on the batch: vision tower, prefill
               and decode G times
    nrs        one ``model.generate(num_return_sequences=G)``: vision once, but the prompt is
               copied G times before the prefill
    shared     ``core.models.sampling.sample``: vision and prefill once per prompt, the KV cache
               repeated to B*G rows

Inputs are processed once beforehand (the processor's cost is the same for all three). Timing is
the best of ``--repeats`` runs after one warm-up, with a device sync. Writes
bench/results/sampling.json (sampling_quick.json with --quick) and prints a table.

Deliberately left out: the parse/score of answers and any real checkpoint (none is reachable here);
a tiny model is launch-bound on a GPU, so its ratios understate what a real model's prefill costs.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from core.models.adapters import get_adapter, vision_token_ids
from core.models.sampling import sample
from core.models.tinymodel import build_tiny

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _best(fn, repeats: int, device: str) -> float:
    fn()  # warm-up: kernels, allocator
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return min(times)


def _inputs(family: str, proc, batch: int):
    ad = get_adapter(family)
    rng = np.random.default_rng(0)
    exprs = [
        "the white van behind the bus",
        "the pedestrian on the far left",
        "traffic light",
        "the largest truck",
    ]
    texts, images = [], []
    for i in range(batch):
        images.append(Image.fromarray(rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)))
        task = "ground" if i % 2 else "rec"
        msgs = ad.build_messages(task, exprs[i % len(exprs)], None)
        texts.append(proc.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False))
    return proc(images=images, text=texts, padding=True, return_tensors="pt")


def run_case(family: str, long_prompt: bool, args, workdir: Path) -> list[dict]:
    from transformers import AutoModelForImageTextToText, AutoProcessor

    path = build_tiny(
        family, workdir / f"{family}_{'long' if long_prompt else 'default'}", long_prompt=long_prompt
    )
    proc = AutoProcessor.from_pretrained(path)
    dtype = torch.bfloat16 if args.device.startswith("cuda") and args.bf16 else torch.float32
    model = AutoModelForImageTextToText.from_pretrained(path, dtype=dtype).to(args.device).eval()
    inp = _inputs(family, proc, args.batch).to(args.device)
    if inp["pixel_values"].is_floating_point():
        inp["pixel_values"] = inp["pixel_values"].to(dtype)
    g, n = args.samples, args.new_tokens
    suppress = vision_token_ids(proc.tokenizer, model.config)
    gen_kw = dict(do_sample=True, temperature=1.0, top_p=1.0, max_new_tokens=n, min_new_tokens=n)

    @torch.no_grad()
    def separate():
        for _ in range(g):
            model.generate(**inp, **gen_kw)

    @torch.no_grad()
    def nrs():
        model.generate(**inp, num_return_sequences=g, **gen_kw)

    gen = torch.Generator(device=args.device).manual_seed(0)

    def shared():
        r = sample(
            model, inp, g, max_new_tokens=n, generator=gen, eos_token_ids=(), suppress_token_ids=suppress
        )
        assert r.tokens.shape == (args.batch * g, n)

    image_tokens = int((inp["input_ids"] == model.config.image_token_id).sum(-1).float().mean())
    rows = []
    for name, fn in (("separate", separate), ("nrs", nrs), ("shared", shared)):
        s = _best(fn, args.repeats, args.device)
        rows.append(
            {
                "family": family,
                "variant": "long_prompt" if long_prompt else "default",
                "image_tokens": image_tokens,
                "prompt_tokens": int(inp["input_ids"].shape[1]),
                "method": name,
                "seconds": round(s, 4),
                "samples_per_s": round(args.batch * g / s, 2),
            }
        )
        print(
            f"{family:11s} {rows[-1]['variant']:11s} {image_tokens:4d} img tok  {name:8s} "
            f"{s * 1000:8.1f} ms  {rows[-1]['samples_per_s']:8.1f} samples/s",
            flush=True,
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="auto")
    p.add_argument("--batch", type=int, default=4, help="prompts per call (B)")
    p.add_argument("--samples", type=int, default=8, help="samples per prompt (G)")
    p.add_argument("--new-tokens", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--bf16", action="store_true", help="bfloat16 weights on CUDA (default float32)")
    p.add_argument("--families", default="internvl,qwen2_5_vl")
    p.add_argument("--quick", action="store_true", help="1 repeat, 16 new tokens")
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    if a.device == "auto":
        a.device = "cuda" if torch.cuda.is_available() else "cpu"
    if a.quick:
        a.repeats, a.new_tokens = 1, 16
    torch.manual_seed(0)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for fam in a.families.split(","):
            for long_prompt in (False, True):
                rows += run_case(fam, long_prompt, a, Path(tmp))
    speedups = {}
    for r in rows:
        if r["method"] != "shared":
            continue
        base = {
            x["method"]: x["seconds"]
            for x in rows
            if (x["family"], x["variant"]) == (r["family"], r["variant"])
        }
        speedups[f"{r['family']}/{r['variant']}"] = {
            "vs_separate": round(base["separate"] / r["seconds"], 2),
            "vs_num_return_sequences": round(base["nrs"] / r["seconds"], 2),
        }
    result = {
        "benchmark": "sampling",
        "device": torch.cuda.get_device_name(0)
        if a.device.startswith("cuda")
        else f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
        "torch": torch.__version__,
        "transformers": __import__("transformers").__version__,
        "settings": {
            "batch": a.batch,
            "samples": a.samples,
            "new_tokens": a.new_tokens,
            "repeats": a.repeats,
            "dtype": "bfloat16" if a.device.startswith("cuda") and a.bf16 else "float32",
        },
        "results": rows,
        "speedup": speedups,
    }
    out = a.out or RESULTS / ("sampling_quick.json" if a.quick else "sampling.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(out)
    print(json.dumps(speedups, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
