"""Scoring throughput of `curate score` (samples/s at G = 8), shared-prefix vs transformers' ways.

    .venv/bin/python -m bench.bench_score [--samples 24] [--quick]

The whole scoring path runs for each method (``curate.score.score_chunk``: prompt building, image
processing, sampling, parsing, IoU, rows); only the backend's ``sample`` differs:

    shared     ``TransformersBackend``: vision + prefill once per sample, KV cache repeated G times
    separate   G calls of ``model.generate(do_sample=True)`` per batch (vision + prefill G times)
    nrs        one ``model.generate(num_return_sequences=G)`` per batch (vision once, prefill G times)

Cases: the embedded tiny model (16 image tokens) and a tiny InternVL built with a long image prompt
(>= 256 image tokens). Every answer decodes exactly ``--new-tokens`` tokens (EOS disabled) so the
methods do the same decoding work. Writes bench/results/score.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

from core.models.backend import EMBEDDED_TINY
from core.models.hf import TransformersBackend
from core.models.protocol import Completion, request_seed
from core.models.tinymodel import build_tiny
from core.samples import select_samples
from core.workspace import Workspace
from curate.score import ScoreConfig, score_chunk
from pipelines import curation

REPO = Path(__file__).resolve().parent.parent


class _GenerateBackend(TransformersBackend):
    """Baselines: answers from ``model.generate``; log-probs from its returned logits."""

    nrs = False

    def sample(self, requests, n_samples, gen):
        out = []
        for sl in self._chunks(len(requests)):
            chunk = list(requests[sl])
            inputs, sizes = self.prepare(chunk)
            torch.manual_seed(request_seed(gen.seed, chunk[0]))
            kw = dict(
                do_sample=True,
                temperature=gen.temperature,
                top_p=gen.top_p,
                max_new_tokens=gen.max_new_tokens,
                min_new_tokens=gen.max_new_tokens,
                suppress_tokens=self.suppress_ids,
                pad_token_id=self.pad_id,
                return_dict_in_generate=True,
                output_logits=True,
            )
            rows = []  # per (prompt b, answer g): (ids, logprobs)
            with torch.no_grad():
                calls = [dict(num_return_sequences=n_samples)] if self.nrs else [{} for _ in range(n_samples)]
                for extra in calls:
                    res = self.model.generate(**inputs, **kw, **extra)
                    new = res.sequences[:, inputs["input_ids"].shape[1] :]
                    lp = torch.stack(res.logits, 1).float().log_softmax(-1).gather(-1, new[..., None])[..., 0]
                    rows.append((new.tolist(), lp.tolist()))
            group_rows = []
            for b in range(len(chunk)):
                if self.nrs:
                    ids, lps = rows[0]
                    group_rows.append(
                        [(ids[b * n_samples + g], lps[b * n_samples + g]) for g in range(n_samples)]
                    )
                else:
                    group_rows.append([(rows[g][0][b], rows[g][1][b]) for g in range(n_samples)])
            for b in range(len(chunk)):
                group = []
                for ids, lps in group_rows[b]:
                    text = self.tokenizer.decode(ids, skip_special_tokens=False)
                    group.append(Completion.of(text, ids, lps, sizes[b]))
                out.append(group)
        return out


class SeparateBackend(_GenerateBackend):
    nrs = False


class NRSBackend(_GenerateBackend):
    nrs = True


def coda_rows(n: int, prefix: str = "bench-score-") -> list[dict]:
    """The first ``n`` CODA samples of the embedded sample data, converted into a fresh workspace."""
    from rich.console import Console

    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    ws = Workspace(tmp / "ws")
    curation.convert_all(ws, ws.root / "sample_data", Console(quiet=True))
    with ws.connect(read_only=True) as con:
        rows = select_samples(con, "coda")
    return rows.slice(0, n).to_pylist()


def run_case(name: str, path: Path, rows, args) -> list[dict]:
    cfg = ScoreConfig(n_samples=args.g, max_new_tokens=args.new_tokens, batch_size=args.batch_size, seed=0)
    results = []
    for method, cls in (("separate", SeparateBackend), ("nrs", NRSBackend), ("shared", TransformersBackend)):
        backend = cls.from_pretrained(path, name=name, batch_size=args.batch_size)
        backend.eos_ids = ()  # every answer decodes the full --new-tokens: equal work for all methods
        score_chunk(rows[: args.batch_size], backend, cfg, "warmup")
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            table = score_chunk(rows, backend, cfg, "bench")
            best = min(best, time.perf_counter() - t0)
        assert table.num_rows == len(rows) * args.g
        r = dict(
            case=name,
            method=method,
            samples=len(rows),
            seconds=round(best, 3),
            samples_per_s=round(len(rows) / best, 2),
        )
        results.append(r)
        print(f"{name:12s} {method:9s} {r['samples_per_s']:8.2f} samples/s ({best:.2f} s)", flush=True)
    base = {r["method"]: r["samples_per_s"] for r in results}
    for r in results:
        r["vs_separate"] = round(r["samples_per_s"] / base["separate"], 2)
        r["vs_nrs"] = round(r["samples_per_s"] / base["nrs"], 2)
    return results


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=24)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--new-tokens", type=int, default=24)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    args.g = 8
    if args.quick:
        args.samples, args.repeats = 8, 1
    torch.set_num_threads(max(1, torch.get_num_threads()))

    rows = coda_rows(args.samples)
    long_path = build_tiny("internvl", Path(tempfile.mkdtemp(prefix="bench-long-")), long_prompt=True)
    results = run_case("embedded", EMBEDDED_TINY, rows, args) + run_case("long_prompt", long_path, rows, args)
    out = REPO / "bench" / "results" / ("score_quick.json" if args.quick else "score.json")
    out.write_text(
        json.dumps(
            dict(
                benchmark="score",
                command="python -m bench.bench_score" + (" --quick" if args.quick else ""),
                machine=dict(cpu_count=__import__("os").cpu_count(), platform=platform.platform()),
                settings=dict(
                    G=args.g, new_tokens=args.new_tokens, batch_size=args.batch_size, samples=len(rows)
                ),
                results=results,
                targets={"long_prompt vs separate": ">= 4x", "long_prompt vs nrs": ">= 1.5x"},
            ),
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
