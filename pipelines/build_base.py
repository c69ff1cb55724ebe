"""Build the embedded base model (``curate/models/base/``): an InternVL that sees unseen scenes.

    make base-model                      # = python -m pipelines.build_base (resumes where it stopped)
    python -m pipelines.build_base --steps 5000 --seed 0

The embedded ``tiny`` model (1.5M parameters, one 112 px tile, 16 image tokens) memorises its
corpus; this one is trained to generalise, on a stream of freshly generated worlds that the
reproduction benchmark, the sample data and every ``curate sample --seed S`` with S < 10,000 never
use. What it is, and why (measured probes in the README's "The base model" section):

- InternVL architecture (``InternVLForConditionalGeneration``, a qwen2 text model), loaded like any
  checkpoint by ``AutoProcessor`` + ``AutoModelForImageTextToText``;
- one token per coordinate: every integer 0-1000 is one token, so ``[[x1, y1, x2, y2]]`` costs 4
  coordinate tokens and the text stays byte for byte InternVL's answer;
- structure in the initialisation, not in the architecture: 2-D sine-cosine patch position
  embeddings, and sine-cosine coordinate embeddings (input and output rows), so that neighbouring
  positions and neighbouring coordinates start out similar;
- bf16 autocast on the CPU (AVX-512 BF16 / AMX), fp32 master weights;
- AdamW, linear warm-up, constant learning rate, linear cool-down over the last ``cooldown``
  share of the steps (the loss keeps falling at a constant rate; a cosine would decay too early);
- data: world ``w`` (generator seed ``WORLD_SEED0 + w``, benchmark layout: RefCOCO/+/g, CODA,
  BDD100K, every split, clean labels) is generated and converted when step ``w * world_steps``
  is reached; batches are drawn uniformly from the last ``pool`` worlds;
- a held-out curve: every ``eval_every`` steps greedy answers on a fixed draw of samples of a
  held-out world (``HELDOUT_SEED``) and of the current training world; the best held-out
  checkpoint is the one kept (stopping on the curve).

Resumable: ``<work>/ckpt`` holds the model, optimizer and build state (atomic folder swap); a
killed build restarts from it. Across sessions the committed ``curate/models/base/`` folder
(weights + ``build.json`` with the step and the curve) is a resume point too: the optimizer's
moments restart from zero with a short warm-up (``resume_warmup``).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from curate.models.backend import TransformersBackend
from curate.models.tinymodel import COORD_TOKENS, build_tiny
from curate.workspace import Workspace, write_file_atomic
from pipelines import repro_data
from pipelines.curate_sample import convert_entries
from train.data import samples_of
from train.evaluate import evaluate
from train.sft import sft_loss

REPO = Path(__file__).resolve().parents[1]
WORLD_SEED0 = 10_000  # training worlds: 10_000, 10_001, ...
HELDOUT_SEED = 9_000  # the held-out world of the curve (never trained on)
DATASETS = ("refcoco", "refcoco+", "refcocog", "coda", "bdd100k")
SPLITS = ("train", "val", "test", "testA", "testB")


@dataclass(frozen=True)
class BaseBuildConfig:
    out: str = str(REPO / "curate" / "models" / "base")
    work: str = str(REPO / "build" / "base")
    seed: int = 0
    steps: int = 5000  # planned at 6,000; the committed build was shortened to 5,000 at step 3,800
    batch_size: int = 16
    lr: float = 1e-3
    warmup: int = 300
    resume_warmup: int = 100
    cooldown: float = 0.15
    weight_decay: float = 0.05
    max_grad_norm: float = 1.0
    world_steps: int = 375  # a world of ~6,000 samples per 375 x 16 draws: each sample about once
    pool: int = 3
    quick_worlds: bool = False  # repro_data.QUICK-sized worlds (tests)
    eval_every: int = 400
    eval_n: int = 48  # per family (rec / ground) and per world
    ckpt_every: int = 200
    autocast: bool = True
    # architecture
    image_size: int = 224
    max_tiles: int = 1
    text_hidden: int = 256
    text_layers: int = 4
    text_heads: int = 4
    text_kv_heads: int = 2
    text_ffn: int = 768
    vision_hidden: int = 192
    vision_layers: int = 4
    vision_heads: int = 3
    vision_ffn: int = 768

    def dims(self) -> dict[str, int]:
        keys = ("text_hidden", "text_layers", "text_heads", "text_kv_heads", "text_ffn")
        keys += ("vision_hidden", "vision_layers", "vision_heads", "vision_ffn")
        return {k: getattr(self, k) for k in keys}


# ----------------------------------------------------------------------------------------------
# initialisation
def sincos(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """[N] positions -> [N, dim] sine-cosine features (the transformer's own encoding)."""
    half = dim // 2
    freq = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float64) / half)
    ang = positions.double()[:, None] * freq[None, :]
    out = torch.zeros(len(positions), dim, dtype=torch.float64)
    out[:, 0 : 2 * half : 2], out[:, 1 : 2 * half : 2] = ang.sin(), ang.cos()
    return out.float()


@torch.no_grad()
def structured_init(model, tokenizer, std: float = 0.02) -> None:
    """2-D sine-cosine patch positions; sine-cosine rows for the coordinate tokens (in and out)."""
    emb = model.model.vision_tower.embeddings
    pos = emb.position_embeddings  # [1, 1 + n*n, d]
    d = pos.shape[-1]
    n = int(round((pos.shape[1] - 1) ** 0.5))
    ys, xs = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    grid = torch.cat([sincos(ys.flatten() * 4.0, d // 2), sincos(xs.flatten() * 4.0, d - d // 2)], dim=1)
    pos[0, 1:] = grid * 0.5
    pos[0, :1] = 0.0
    ids = torch.tensor(tokenizer.convert_tokens_to_ids(COORD_TOKENS))
    values = torch.arange(len(COORD_TOKENS), dtype=torch.float64) / 4.0  # a period of ~25 units at most
    for table in (model.get_input_embeddings().weight, model.get_output_embeddings().weight):
        feats = sincos(values, table.shape[1])
        table[ids] = feats / feats.norm(dim=1, keepdim=True) * (std * math.sqrt(table.shape[1]))


# ----------------------------------------------------------------------------------------------
# data
def world(work: Path, seed: int, quick: bool = False) -> list:
    """Every converted sample of the clean benchmark-layout world ``seed`` (generated once)."""
    root = work / "worlds" / str(seed)
    ws = Workspace(root / "ws")
    if not ws.db_path.exists():
        entries = repro_data.write_benchmark(
            root / "data", seed, noise=0.0, sizes=dict(repro_data.QUICK) if quick else None
        )
        for _ in convert_entries(ws, entries):
            pass
    return samples_of(ws, [(d, s) for d in DATASETS for s in SPLITS])


def eval_draw(examples: list, n: int, seed: int) -> list:
    """A fixed draw of ``n`` rec and ``n`` ground samples (the curve's points)."""
    rng = random.Random(seed)
    rec = [e for e in examples if e.task == "rec"]
    ground = [e for e in examples if e.task == "ground"]
    return rng.sample(rec, min(n, len(rec))) + rng.sample(ground, min(n, len(ground)))


# ----------------------------------------------------------------------------------------------
# checkpoints
def _save(backend, path: Path, state: dict, opt=None, dtype=None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model = backend.model
    if dtype is not None:
        sd = {k: v.to(dtype) if v.is_floating_point() else v for k, v in model.state_dict().items()}
        model.save_pretrained(tmp, state_dict=sd, safe_serialization=True)
    else:
        model.save_pretrained(tmp, safe_serialization=True)
    backend.processor.save_pretrained(tmp)
    model.generation_config.save_pretrained(tmp)
    if opt is not None:
        torch.save({"opt": opt.state_dict(), "torch_rng": torch.get_rng_state()}, tmp / "optimizer.pt")
    write_file_atomic(tmp / "build.json", json.dumps(state, indent=1) + "\n")
    old = path.with_name(path.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if path.exists():
        path.rename(old)
    tmp.rename(path)
    shutil.rmtree(old, ignore_errors=True)


def lr_at(step: int, cfg: BaseBuildConfig, warm_from: int) -> float:
    warm = cfg.warmup if warm_from == 0 else cfg.resume_warmup
    if step - warm_from < warm:
        return cfg.lr * (step - warm_from + 1) / warm
    start = int(cfg.steps * (1 - cfg.cooldown))
    if step >= start:
        return cfg.lr * max(0.0, (cfg.steps - step) / max(1, cfg.steps - start))
    return cfg.lr


def _curve_point(backend, step: int, held: list, train: list, max_new_tokens: int) -> dict:
    point = {"step": step}
    for name, ex in (("heldout", held), ("train", train)):
        r = evaluate(backend, ex, batch_size=32, max_new_tokens=max_new_tokens)  # fixed: one curve
        for fam, task in (("rec", "rec"), ("ground", "ground")):
            rows = [s for s in r.samples if s.task == task]
            point[f"{name}_{fam}_miou"] = float(np.mean([s.iou for s in rows])) if rows else None
            point[f"{name}_{fam}_acc50"] = float(np.mean([s.iou >= 0.5 for s in rows])) if rows else None
        point[f"{name}_format"] = r.overall.format_rate
    return point


def build(cfg: BaseBuildConfig, log=print) -> Path:
    work, out = Path(cfg.work), Path(cfg.out)
    work.mkdir(parents=True, exist_ok=True)
    ckpt = work / "ckpt"
    torch.manual_seed(cfg.seed)
    start, curve, warm_from, best, seconds = 0, [], 0, None, 0.0
    if (ckpt / "build.json").is_file():
        src = ckpt
    elif (out / "build.json").is_file() and json.loads((out / "build.json").read_text()).get("step"):
        src = out
    else:
        src = None
    if src is None:
        init = work / "init"
        build_tiny(
            "internvl",
            init,
            seed=cfg.seed,
            image_size=cfg.image_size,
            init_std=0.02,
            coord_tokens=True,
            max_tiles=cfg.max_tiles,
            **cfg.dims(),
        )
        backend = TransformersBackend.from_pretrained(init, name="base", device="cpu", dtype="float32")
        structured_init(backend.model, backend.tokenizer)
        backend.model.generation_config.max_new_tokens = 96
    else:
        backend = TransformersBackend.from_pretrained(src, name="base", device="cpu", dtype="float32")
        state = json.loads((src / "build.json").read_text())
        start, best, seconds = state["step"], state.get("best"), state.get("seconds", 0.0)
        # the committed folder's curve runs past its (best) weights: keep the points those weights saw
        curve = [pt for pt in state["curve"] if pt["step"] <= start]
        warm_from = 0 if src == ckpt else start
        log(f"resuming from {src} at step {start}")
    model = backend.model
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.98))
    if src == ckpt and (ckpt / "optimizer.pt").is_file():
        extra = torch.load(ckpt / "optimizer.pt", weights_only=True)
        opt.load_state_dict(extra["opt"])
        torch.set_rng_state(extra["torch_rng"])
    held_all = world(work, HELDOUT_SEED, cfg.quick_worlds)
    held = eval_draw([e for e in held_all if e.split != "train"], cfg.eval_n, cfg.seed)
    pools: dict[int, list] = {}
    pool: list = []

    def state(step: int) -> dict:
        return {
            "command": f"python -m pipelines.build_base --steps {cfg.steps} --seed {cfg.seed}",
            "config": asdict(cfg) | {"out": "curate/models/base", "work": "build/base"},
            "world_seeds": [WORLD_SEED0, WORLD_SEED0 + step // cfg.world_steps],
            "heldout_seed": HELDOUT_SEED,
            "parameters": sum(p.numel() for p in model.parameters()),
            "step": step,
            "best": best,
            "curve": curve,
            "seconds": seconds,
        }

    t_last = time.perf_counter()
    ema = None
    for step in range(start, cfg.steps):
        w = step // cfg.world_steps
        for old in [k for k in pools if k <= w - cfg.pool]:
            del pools[old]
            shutil.rmtree(work / "worlds" / str(WORLD_SEED0 + old), ignore_errors=True)
        wanted = range(max(0, w - cfg.pool + 1), w + 1)
        if any(k not in pools for k in wanted):  # the pool changes once per world_steps, not per step
            for k in wanted:
                if k not in pools:
                    pools[k] = world(work, WORLD_SEED0 + k, cfg.quick_worlds)
            pool = [e for k in sorted(pools) for e in pools[k]]
        rng = np.random.default_rng([cfg.seed, step])
        batch = [pool[i] for i in rng.integers(0, len(pool), cfg.batch_size)]
        lr = lr_at(step, cfg, warm_from)
        for g in opt.param_groups:
            g["lr"] = lr
        model.train()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast):
            loss, _ = sft_loss(backend, batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
        opt.step()
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        done = step + 1
        now = time.perf_counter()
        seconds += now - t_last
        t_last = now
        if done % 50 == 0:
            log(
                f"step {done}/{cfg.steps} loss {ema:.4f} lr {lr:.2e} world {WORLD_SEED0 + w} {seconds / 60:.1f} min"
            )
        if done % cfg.eval_every == 0 or done == cfg.steps:
            model.eval()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast):
                point = _curve_point(
                    backend, done, held, eval_draw(pools[w], cfg.eval_n, cfg.seed + done), 96
                )
            point["loss_ema"] = ema
            point["lr"] = lr
            curve.append(point)
            log(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in point.items()}))
            score = (point["heldout_rec_miou"] or 0.0) + (point["heldout_ground_miou"] or 0.0)
            if best is None or score > best["score"]:
                best = {"step": done, "score": score}
                _save(backend, out, state(done), dtype=torch.bfloat16)
                log(f"best held-out so far: step {done} -> {out}")
            else:
                # keep the committed folder's curve current, weights stay the best
                rec = json.loads((out / "build.json").read_text())
                rec["curve"], rec["latest_step"] = curve, done
                write_file_atomic(out / "build.json", json.dumps(rec, indent=1) + "\n")
            t_last = time.perf_counter()
        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            _save(backend, ckpt, state(done), opt)
            t_last = time.perf_counter()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = BaseBuildConfig()
    for f, v in asdict(defaults).items():
        kind = type(v)
        if kind is bool:
            p.add_argument(
                f"--{f.replace('_', '-')}", type=lambda s: s.lower() in ("1", "true", "yes"), default=v
            )
        else:
            p.add_argument(f"--{f.replace('_', '-')}", type=kind, default=v)
    a = vars(p.parse_args(argv))
    cfg = replace(defaults, **a)
    print(build(cfg))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
