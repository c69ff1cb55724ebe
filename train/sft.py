"""`train sft`: the supervised baseline (and how the embedded tiny model is taught its format).

One loop: draw a batch of manifest rows -> render each target box in the model family's own
convention (the adapter: InternVL 0-1000, Qwen2.5-VL resized-input pixels) -> next-token
cross-entropy on the answer tokens only -> AdamW step with warm-up + cosine. The answer log-probs
come from ``completion_logprobs``, the same function the GRPO policy forward uses, so SFT and GRPO
see identical prompts, image encoding and answer tokenisation. ``coord_sigma`` > 0 softens each
coordinate token's target to a Gaussian that wide over the coordinate tokens
(``train.losses.soft_coordinate_nll``, the loss the embedded models were built with), for models
that write a coordinate as one token.

The rows come from GRPO's own schedule and sampler (``train.curriculum``: ``load_curriculum`` of a
plan or manifests, ``CurriculumSampler``), so with the same plan, steps, seed and batch size (GRPO's
prompts per step, rollouts used once) SFT draws exactly the prompts a GRPO run draws, with their
labels: the same stages, dataset mix and easy weight m(t) at every step.

Writes the run folder (``train sft``: ``<workspace>/runs/sft/<run_id>/``): config.toml (the
resolved config, core/config.py), curriculum.json, metrics.jsonl, with ``snapshot_every`` the model
every that many steps in ``snapshots/step-<N>/model/`` (weights only, for a val curve; not a
checkpoint to resume from), and last ``model/`` (renamed into place when complete: a run with
``model/`` is finished, and is not trained over unless asked).

Several processes (``accelerate launch``, DDP or FSDP2 by its config, train/distributed.py): every
process draws the same batch and trains on its slice, each slice's token sum divided by the whole
batch's token count, so the step is the one process's step; the final model is gathered into one
ordinary folder. One process runs exactly as it always did.

Deliberately left out: packing, mixed precision on CPU, resuming.
Run: ``train sft --plan workspace/manifests/plan.json --run-id demo`` (or ``--manifest F``).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from core.config import config_toml
from core.models.backend import load_backend
from core.models.hf import TransformersBackend
from core.models.sampling import completion_logits, completion_logprobs
from core.models.tinymodel import COORD_TOKENS
from core.samples import requests_for
from core.workspace import write_file_atomic
from train import distributed
from train.checkpoint import seed_everything, step_folders
from train.curriculum import Curriculum, CurriculumSampler, from_examples
from train.data import Example
from train.losses import lr_at, soft_coordinate_nll


@dataclass(frozen=True)
class SFTConfig:
    model: str = "base"
    out: str = "workspace/runs/sft/run"  # the run folder (config, metrics, model/)
    steps: int = 500
    batch_size: int = 16
    lr: float = 1e-5
    warmup: float = 0.1
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    seed: int = 0
    log_every: int = 10
    trust_remote_code: bool = False
    # > 0: each coordinate token's target is a Gaussian this many units wide over the coordinate
    # tokens (soft_coordinate_nll); 0: one-hot cross-entropy on every answer token
    coord_sigma: float = 0.0
    # > 0: the model every this many steps (before the last) in snapshots/step-<N>/model/
    snapshot_every: int = 0


def answer_tokens(backend, batch: list[Example], sizes) -> list[list[int]]:
    """Target answers as token ids (ending in EOS), in the family's coordinate convention."""
    ad = backend.adapter
    texts = [
        ad.answer_text(e.boxes, ad.default_label(e.task, e.prompt_text, e.category), (e.width, e.height), s)
        for e, s in zip(batch, sizes, strict=True)
    ]
    return backend.encode_answers(texts)


def pad_right(seqs: Sequence[Sequence[int]], pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, T] ids and bool mask from ragged token lists (right padding)."""
    t = max((len(s) for s in seqs), default=0)
    ids = torch.full((len(seqs), t), pad_id, dtype=torch.long)
    mask = torch.zeros((len(seqs), t), dtype=torch.bool)
    for i, s in enumerate(seqs):
        ids[i, : len(s)] = torch.tensor(list(s), dtype=torch.long)
        mask[i, : len(s)] = True
    return ids, mask


def coordinate_ids(tokenizer) -> torch.Tensor:
    """The token of each coordinate value 0-1000 (``COORD_TOKENS``), for ``coord_sigma``; a
    ValueError where the tokenizer writes coordinates in several tokens (digits) instead."""
    ids = tokenizer.convert_tokens_to_ids(COORD_TOKENS)
    unk = tokenizer.unk_token_id
    if len(set(ids)) != len(ids) or any(i is None or i == unk for i in ids):
        raise ValueError(
            "--coord-sigma needs a model that writes each coordinate 0-1000 as one token; this "
            "tokenizer spells them in pieces: train with --coord-sigma 0"
        )
    return torch.tensor(ids, dtype=torch.long)


def sft_loss(
    backend, batch: list[Example], model=None, coord_sigma: float = 0.0, coord_ids: torch.Tensor | None = None
) -> tuple[torch.Tensor, int]:
    """Mean negative log-likelihood of the target answer tokens; (loss, n_tokens). ``model``: the
    module to run (default ``backend.model``; several processes: the wrapped one). ``coord_sigma``
    > 0: the coordinate tokens' targets are Gaussians that wide (``soft_coordinate_nll``; its
    ``coord_ids`` from ``coordinate_ids``), still averaged over every answer token."""
    inputs, sizes = backend.prepare(requests_for(batch))
    ids, mask = pad_right(answer_tokens(backend, batch, sizes), backend.pad_id)
    ids, mask = ids.to(backend.device), mask.to(backend.device)
    module = backend.model if model is None else model
    n = int(mask.sum())
    if coord_sigma > 0:
        if coord_ids is None:
            raise ValueError("coord_sigma > 0 needs coord_ids (train.sft.coordinate_ids)")
        logits = completion_logits(module, inputs, ids, mask, 1)  # [B, T, V]
        return soft_coordinate_nll(logits, ids, mask, coord_ids.to(ids.device), coord_sigma)[0], n
    lp = completion_logprobs(module, inputs, ids, mask, 1)  # [B, T]
    return -(lp * mask).sum() / max(1, n), n


def train_sft(
    data: Curriculum | Sequence[Example], cfg: SFTConfig, backend=None, log=print, overwrite: bool = False
) -> Path:
    """Fine-tune ``cfg.model`` on a schedule over ``cfg.steps`` (``train.curriculum.load_curriculum``)
    or on rows in hand (one stage, by ``weight``) into the run folder ``cfg.out``; returns its
    ``model/``. A finished run (one with ``model/``) is refused unless ``overwrite``."""
    curriculum = data if isinstance(data, Curriculum) else from_examples(list(data), cfg.steps)
    if curriculum.total_steps != cfg.steps:
        raise ValueError(f"the schedule covers {curriculum.total_steps} steps, SFT runs {cfg.steps}")
    out = Path(cfg.out)
    if (out / "model").is_dir() and not overwrite:
        raise ValueError(
            f"SFT run {out.name} is finished ({out / 'model'}): pass another --run-id, or --overwrite to train it again"
        )
    seed_everything(cfg.seed)
    acc = distributed.make_accelerator()
    multi = acc.num_processes > 1 or distributed.is_fsdp(acc)  # else: the one-process path as before
    if multi and cfg.batch_size % acc.num_processes:
        raise ValueError(f"batch size {cfg.batch_size} must split evenly over {acc.num_processes} processes")
    main = acc.is_main_process
    if not main:
        log = lambda *_: None  # noqa: E731 - process 0 reports
    if backend is None:
        kw = dict(device=str(acc.device), dtype="float32") if multi else {}
        backend = load_backend(cfg.model, trust_remote_code=cfg.trust_remote_code, **kw)
    if not isinstance(backend, TransformersBackend):
        raise ValueError("train sft needs a transformers model (not the fake backend)")
    if cfg.coord_sigma < 0:
        raise ValueError(f"coord_sigma {cfg.coord_sigma}: 0 (one-hot) or a width in coordinate units")
    if cfg.snapshot_every < 0:
        raise ValueError(f"snapshot_every {cfg.snapshot_every}: 0 (none) or a number of steps")
    coord_ids = coordinate_ids(backend.tokenizer) if cfg.coord_sigma > 0 else None
    model = backend.model
    model.train()
    opt = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay
    )
    call = None
    if multi:  # DDP or FSDP2 by the accelerate config; the forward goes through the wrapper
        wrapped, opt = distributed.prepare(acc, model, opt)
        call = distributed.RootForward(model, wrapped)
    if main:
        out.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(out / "snapshots", ignore_errors=True)  # an earlier, unfinished try's (no resume)
        write_file_atomic(out / "config.toml", config_toml(cfg, "resolved `train sft` config"))
        write_file_atomic(out / "curriculum.json", json.dumps(curriculum.describe(), indent=2, default=str))
    sampler = CurriculumSampler(curriculum, cfg.seed)  # GRPO's: the same seed draws the same rows
    metrics = open(out / "metrics.jsonl", "w") if main else open(os.devnull, "w")
    t0, ema = time.perf_counter(), None
    for step in range(cfg.steps):
        lr = lr_at(step, cfg.steps, cfg.lr, cfg.warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        stage, _ = curriculum.at(step)
        batch = sampler.draw(step, cfg.batch_size)
        if not multi:
            loss, n_tok = sft_loss(backend, batch, coord_sigma=cfg.coord_sigma, coord_ids=coord_ids)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite SFT loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
        else:
            loss, n_tok, gn = _sharded_step(acc, backend, call, batch, opt, cfg, step, coord_ids)
        opt.step()
        ema = loss.item() if ema is None else 0.9 * ema + 0.1 * loss.item()
        row = dict(
            step=step + 1,
            stage=stage.index,
            loss=loss.item(),
            loss_ema=ema,
            lr=lr,
            grad_norm=float(gn),
            tokens=n_tok,
        )
        metrics.write(json.dumps(row) + "\n")
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            rate = (step + 1) / (time.perf_counter() - t0)
            log(f"step {step + 1}/{cfg.steps} loss {ema:.4f} lr {lr:.2e} {rate:.2f} steps/s")
        if cfg.snapshot_every > 0 and (step + 1) % cfg.snapshot_every == 0 and step + 1 < cfg.steps:
            folder = out / "snapshots" / f"step-{step + 1:06d}" / "model"
            folder.parent.mkdir(parents=True, exist_ok=True)
            _save_model(acc, multi, model, backend, folder)
    metrics.close()
    model.eval()
    # only with overwrite does a model/ exist here: a finished run was refused above
    _save_model(acc, multi, model, backend, out / "model")  # renamed last: a run with model/ is finished
    return out / "model"


def snapshots(run_dir: Path) -> list[Path]:
    """A run's complete snapshots (``snapshot_every``), oldest first: ``snapshots/step-<N>/`` folders
    holding a ``model/`` (renamed into place when whole, so a kill leaves none half-written)."""
    return step_folders(Path(run_dir) / "snapshots", lambda p: (p / "model").is_dir())


def _save_model(acc, multi: bool, model, backend, folder: Path) -> None:
    """``model`` as one ordinary folder at ``folder``, written beside it and renamed into place
    (gathered from the shards where several processes train)."""
    if multi:
        distributed.save_full_model(acc, model, backend.processor, folder)
        return
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp, safe_serialization=True)
    backend.processor.save_pretrained(tmp)
    if model.generation_config is not None:
        model.generation_config.save_pretrained(tmp)
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)


def _sharded_step(acc, backend, call, batch: list[Example], opt, cfg: SFTConfig, step: int, coord_ids=None):
    """This process's slice of the batch: its token sum over the whole batch's token count (times
    the processes, whose gradients DDP / FSDP average), so the gradient is the one-process step's.
    (loss of the whole batch, its tokens, grad norm)."""
    world, rank = acc.num_processes, acc.process_index
    per = len(batch) // world
    mean, n_local = sft_loss(
        backend,
        batch[rank * per : (rank + 1) * per],
        model=call,
        coord_sigma=cfg.coord_sigma,
        coord_ids=coord_ids,
    )
    n_all = int(acc.reduce(torch.tensor([n_local], device=acc.device), reduction="sum").item())
    part = mean * (n_local / max(1, n_all))  # this slice's share of the batch mean
    loss = float(acc.reduce(part.detach().reshape(1), reduction="sum").item())
    if not torch.isfinite(torch.tensor(loss)):
        raise FloatingPointError(f"non-finite SFT loss at step {step}")
    opt.zero_grad(set_to_none=True)
    (part * world).backward()
    gn = acc.clip_grad_norm_(call._model.parameters(), cfg.max_grad_norm)
    return torch.tensor(loss), n_all, gn
