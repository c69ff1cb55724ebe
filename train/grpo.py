"""`train run`: GRPO on curated manifests. One loop: rollout -> reward -> advantage -> loss -> step.

Each step draws ``batch_size / group_size`` prompts from the curriculum (train/curriculum.py),
samples ``group_size`` answers per prompt from the current policy (shared prefix: the image is
encoded and the prompt prefilled once per prompt), scores every answer with the reward scoring
uses (``core.rewards.score_answer``: alpha * IoU + beta * format, through the model adapter's
coordinate map), standardises rewards within each group (the rollout: train/rollout.py), and takes one AdamW step on the clipped
importance-ratio objective with a k3 KL penalty to the frozen starting model (train/losses.py).
The settings are train/config.py's ``GRPOConfig``; checkpoints and RNG state train/checkpoint.py's.
``num_iterations > 1`` reuses a rollout batch for that many steps, the first step's log-probs
serving as the old policy of the later ones. Every log-prob (policy, old policy, reference) is that
of the distribution the answers were sampled from: logits divided by ``temperature``, as TRL does;
``top_p < 1`` is refused (a truncated distribution's log-probs are not modelled).

Run: ``train run --manifest workspace/manifests/stage2.parquet --model tiny`` (or ``--plan
workspace/manifests/plan.json``). Data parallel: ``accelerate launch --multi_gpu --num_processes N
-m train.cli run ...`` (DDP through accelerate; without a GPU the same command runs N gloo
processes on the CPU). Every process draws the same global batch and keeps its slice, and answers
are seeded per (step, prompt position), so N processes train on the batches one process would.
Writes ``<workspace>/runs/<run_id>/``: config.toml (the resolved config; pass it back with
``--config``), curriculum.json, metrics.jsonl (one line per step), checkpoints/step-N/ (model in
safetensors, processor, optimizer, step, sampler state, each process's RNG and any rollout batch
still in use), model/ (the final policy, a normal checkpoint folder), plots/*.png.

Metrics: one line per step, named in train/metrics.py.

Precision: the policy keeps float32 master weights; on CUDA its forwards run under bfloat16
autocast (pure bf16 weights would round away the paper's 5e-7 updates: bf16 has 8 bits of
mantissa). The reference model is never updated; it is loaded and run exactly like the policy
(float32 weights, the same autocast), so that the KL at step 0, with identical weights, is 0.

Sharded (FSDP2, with optional activation checkpointing) under ``accelerate launch --config_file
configs/accelerate/fsdp.yaml``: train/distributed.py, the call sites marked ``distributed.``.
Loss variants (grpo, bnpo, dapo, dr_grpo, gspo, cispo): ``--loss-type``, train/losses.py.

``--engine vllm``: a vLLM worker per process draws the answers, the trainer's weights are pushed
into it after each optimizer step, and the policy term is weighted by truncated importance weights
for the sampler/trainer mismatch (train/vllm_rollout.py, docs/scale-out.md).

Deliberately left out: LoRA, sequence packing, entropy bonuses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import random
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from accelerate.utils import broadcast_object_list
from transformers.utils import logging as hf_logging

from core.models.backend import load_backend
from core.models.hf import TransformersBackend
from core.models.protocol import BackendError
from train import distributed, losses
from train.checkpoint import checkpoints, load_checkpoint, save_checkpoint, save_final, start_run_files
from train.config import GRPOConfig, config_toml
from train.curriculum import Curriculum, load_curriculum
from train.metrics import policy_gradient_variance, progress_bar, step_metrics, summary_line
from train.online import OnlineSampler, Recorder
from train.plots import plot_metrics
from train.rollout import RolloutBatch, TrainingError, agree, collect, processor_batch, set_advantages
from train.vllm_rollout import VLLMRollout, mismatch_metrics


# ----------------------------------------------------------------------------------------------
# loss -> backward
def batch_loss(
    model, batch: RolloutBatch, cfg: GRPOConfig, normaliser: float, autocast, call=None
) -> losses.LossOut:
    """The policy forward on one rollout batch, then its share of the step's GRPO objective
    (``losses.grpo_loss``: its sum / the whole batch's count). Log-probs are those of the
    distribution that sampled: logits / temperature, like the reference's."""
    with autocast():
        logp = distributed.policy_logprobs(
            model, batch.inputs, batch.tokens, batch.mask, cfg.group_size, call, temperature=cfg.temperature
        )  # [B*G, T]
    if cfg.num_iterations > 1 and batch.old_logp is None:
        batch.old_logp = logp.detach()  # first use: the weights that sampled are the weights here
    old = batch.old_logp if batch.old_logp is not None else logp.detach()
    is_ratio = None
    if batch.sampler_logp is not None:  # --engine vllm: drawn by the sampler, weighed towards the trainer
        is_ratio, _ = losses.sampling_correction(
            old, batch.sampler_logp, batch.mask, cfg.is_cap, cfg.is_level
        )
    return losses.grpo_loss(
        logp,
        old,
        batch.ref_logp,
        batch.advantages,
        batch.mask,
        eps_low=cfg.epsilon,
        eps_high=cfg.epsilon_high,
        beta=cfg.beta,
        level=cfg.loss_level,
        normaliser=normaliser,
        kl_ratio=cfg.kl_ratio,
        loss_type=cfg.objective,
        max_len=cfg.max_new_tokens,
        is_ratio=is_ratio,
    )


def accumulate(
    acc, wrapped, bare, buffer: list[RolloutBatch], step: int, cfg, autocast, measure=False, prepare=None
):
    """Loss and backward over the micro-batches, the gradient synchronised on the last one.

    Each micro-batch divides its sum by the count of the whole step (all micro-batches, all
    processes), so the accumulated gradient is exactly that of the step's mean.

    ``measure``: also return ``(sum_u ||g_u||^2, n)`` over this process's n gradient units u, g_u
    being the gradient unit u added (for ``losses.gradient_variance``; None otherwise). A unit is
    one prompt (its G answers) when ``prepare(examples)`` (the processor batch of a part) is given,
    else one micro-batch: each unit runs its own forward and backward, and the units' gradients sum
    to exactly the step's gradient (bnpo's local normaliser stays its micro-batch's). It costs one
    gradient-sized buffer. Every unit then runs unsynchronised and the processes' gradients are
    averaged at the end, as DDP would have: DDP's own averaging, during the last backward, would
    mix that unit's gradient with the other processes' before it could be measured. Returns
    (one ``LossOut`` per micro-batch, the step's loss, the measurement).
    """
    world = acc.num_processes
    level = losses.AGGREGATION[cfg.objective]
    count = float(
        sum(losses.masked_sum_and_count(b.mask.float(), b.mask, level, cfg.max_new_tokens)[1] for b in buffer)
    )
    if world > 1:
        count = float(acc.reduce(torch.tensor([count], device=acc.device), reduction="sum").item())
    normaliser = count / world  # DDP averages the processes' gradients: undo its division
    outs, total, n_units = [], 0.0, 0
    params = [p for p in bare.parameters() if p.requires_grad]
    before = [torch.zeros_like(p) for p in params] if measure else []  # the gradient so far
    unit_sq = torch.zeros((), dtype=torch.float64, device=acc.device)
    for m, batch in enumerate(buffer):
        # bnpo: each micro-batch's own token mean (TRL's "local batch"), averaged over them
        local = max(int(batch.mask.sum()), 1) * len(buffer) if cfg.objective == "bnpo" else normaliser
        parts = batch.split(1, cfg.group_size, prepare) if measure and prepare is not None else [batch]
        part_outs = []
        for j, part in enumerate(parts):
            sync = m == len(buffer) - 1 and j == len(parts) - 1 and not measure
            with contextlib.nullcontext() if sync else acc.no_sync(wrapped):
                out = batch_loss(
                    distributed.view(acc, bare),
                    part,
                    cfg,
                    local,
                    autocast,
                    call=distributed.view(acc, wrapped),
                )
                bad = not bool(torch.isfinite(out.loss))
                if agree(acc, bad):
                    where = f"batch {m + 1}" if bad else "a batch of another process"
                    ids = ", ".join(e.sample_id for e in part.examples)
                    raise TrainingError(
                        f"step {step + 1} {where}: non-finite loss ({out.loss.item()}) on samples {ids}"
                    )
                out.loss.backward()
            if measure:
                unit_sq += losses.gradient_change(params, before)
                n_units += 1
            part_outs.append(out)
        if len(parts) > 1:
            batch.take_old_logp(parts)  # num_iterations > 1: the later steps reuse them
        out = losses.LossOut.combine(part_outs)
        outs.append(out)
        total += out.loss.item() / world
    if measure and world > 1:
        losses.average_gradients(params, world)
    return outs, total, ((float(unit_sq), n_units) if measure else None)


# ----------------------------------------------------------------------------------------------
# the run
@dataclass
class RunResult:
    run_dir: Path
    steps_done: int
    last: dict[str, Any]  # the last step's metrics ({} when nothing ran)
    main: bool = True  # this is process 0 (the one that reports)


def build_curriculum(cfg: GRPOConfig) -> Curriculum:
    return load_curriculum(cfg.plan, cfg.manifests, cfg.max_steps)  # the SFT baseline reads it alike


@dataclass
class Session:
    """What one invocation of ``train_grpo`` holds: the processes, the models, the optimizer, the
    data, the sampler and where the run is written (``open_session`` builds it)."""

    cfg: GRPOConfig
    acc: Any  # accelerate.Accelerator
    run_dir: Path
    curriculum: Curriculum
    backend: TransformersBackend
    bare: torch.nn.Module  # the policy itself
    wrapped: Any  # the policy as the processes train it (DDP, FSDP or itself)
    ref_model: Any  # the frozen reference (None when beta = 0)
    opt: torch.optim.Optimizer
    sampler: OnlineSampler
    autocast: Callable[[], Any]
    say: Callable[[str], None]  # process 0's log
    engine: VLLMRollout | None = None
    record: Recorder | None = None

    def prepare(self, examples: list) -> Any:
        """The processor batch of some prompts (a part of a rollout batch)."""
        return processor_batch(self.backend, examples)


def _name_run(cfg: GRPOConfig, acc, resume: bool) -> tuple[GRPOConfig, Path, Path | None]:
    """Process 0 names the run folder and the others follow; the checkpoint to resume from."""
    names = [cfg.run_id or datetime.now().strftime("grpo-%Y%m%d-%H%M%S")]
    if acc.num_processes > 1:
        broadcast_object_list(names, from_process=0)
    run_dir = Path(cfg.runs_dir) / names[0]
    latest = checkpoints(run_dir)[-1] if resume and checkpoints(run_dir) else None
    if resume and latest is None:
        raise ValueError(f"run {names[0]} has no checkpoint to resume from")
    if not resume and (run_dir / "metrics.jsonl").exists():
        raise ValueError(f"run {names[0]} exists ({run_dir}): pass --resume, or another --run-id")
    return dataclasses.replace(cfg, run_id=names[0]), run_dir, latest


def _load_models(cfg: GRPOConfig, acc, latest: Path | None):
    """(backend, policy, reference or None, autocast): the policy (float32 master weights) and the
    frozen reference, loaded alike."""
    device = acc.device
    use_bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and device.type == "cuda")

    def autocast():
        return torch.autocast(device.type, dtype=torch.bfloat16) if use_bf16 else contextlib.nullcontext()

    # one way to load both: dtype "auto" would give the reference bfloat16 weights on CUDA, and a
    # KL that is not 0 at step 0 although the weights are the same
    kw = dict(trust_remote_code=cfg.trust_remote_code, device=str(device), dtype="float32")
    # a sharded (FSDP) checkpoint has no model folder: the start model, then its shards are loaded
    saved = latest / "model" if latest is not None else None
    backend = load_backend(str(saved) if saved is not None and saved.is_dir() else cfg.model, **kw)
    if not isinstance(backend, TransformersBackend):
        raise BackendError("train run needs a transformers model (the fake backend cannot be trained)")
    ref_model = None
    if cfg.beta > 0:  # the model the run started from, also when resuming
        ref_model = load_backend(cfg.model, **kw).model.eval().requires_grad_(False)
    return backend, backend.model.train(), ref_model, autocast


def open_session(
    cfg: GRPOConfig, resume: bool, log: Callable[[str], None]
) -> tuple[Session, int, list[RolloutBatch] | None]:
    """Everything a run needs, fresh or from its last checkpoint: (session, the step to start
    from, the rollout batch still in use or None). The data is read first, so a bad manifest fails
    before any model loads; the run's files are written last, so nothing that fails leaves any."""
    # cpu= when there is no GPU: `accelerate launch --multi_gpu` then runs gloo processes on CPU.
    acc = distributed.make_accelerator()  # FSDP when the accelerate config says so (train/distributed.py)
    rank, world, main = acc.process_index, acc.num_processes, acc.is_main_process
    say = log if main else (lambda *_: None)
    per_micro = cfg.prompts_per_micro
    if cfg.prompts_per_step % world or (cfg.prompts_per_step // world) % per_micro:
        raise ValueError(
            f"{cfg.prompts_per_step} prompts a step (batch_size {cfg.batch_size} / group_size {cfg.group_size}) "
            f"must split evenly over {world} processes into micro-batches of {per_micro}"
        )
    curriculum = build_curriculum(cfg)
    cfg, run_dir, latest = _name_run(cfg, acc, resume)
    backend, bare, ref_model, autocast = _load_models(cfg, acc, latest)
    opt = torch.optim.AdamW(
        [p for p in bare.parameters() if p.requires_grad],
        lr=cfg.lr,
        betas=(cfg.adam_beta1, cfg.adam_beta2),
        weight_decay=cfg.weight_decay,
    )
    # DDP under `accelerate launch`, FSDP2 (model and optimizer sharded) under its config, the
    # model itself otherwise; the reference sharded like the policy under FSDP
    wrapped, opt = distributed.prepare(acc, bare, opt)
    ref_model = distributed.prepare_frozen(acc, ref_model) if ref_model is not None else None
    sampler = OnlineSampler(curriculum, cfg)  # --curriculum offline: CurriculumSampler's draws
    s = Session(cfg, acc, run_dir, curriculum, backend, bare, wrapped, ref_model, opt, sampler, autocast, say)

    # ---- state: fresh, or the checkpoint's
    torch.manual_seed(cfg.seed + rank)
    np.random.seed(cfg.seed + rank)
    random.seed(cfg.seed + rank)
    start, buffer = 0, None
    if latest is not None:
        start, states = load_checkpoint(acc, latest, opt, sampler, acc.device)
        buffer = [RolloutBatch.from_state(d, acc.device) for d in states] if states is not None else None
        say(f"resumed {run_dir.name} from {latest.name} (step {start})")
    if cfg.engine == "vllm":  # a vLLM worker per process samples (train/vllm_rollout.py)
        s.engine = VLLMRollout(cfg, backend.pad_id, run_dir.name, acc)
        if start > 0:  # it starts from the start model: give it the resumed weights
            s.engine.sync(acc, wrapped)
    if main:
        start_run_files(run_dir, config_toml(cfg), curriculum.describe(), start if resume else None)
    acc.wait_for_everyone()
    s.record = Recorder(run_dir, cfg, acc, sampler, start, resume=latest is not None)  # train_rollouts
    for note in curriculum.notes:
        say(f"note: {note}")
    return s, start, buffer


def train_step(
    s: Session, step: int, buffer: list[RolloutBatch] | None, end: int
) -> tuple[dict[str, Any], list[RolloutBatch] | None]:
    """One step: rollout -> reward -> advantage (a fresh batch every num_iterations steps) -> loss
    -> backward -> clipped AdamW step. Returns (its metrics without the times, the rollout batch
    the next step reuses or None)."""
    cfg, acc = s.cfg, s.acc
    t0 = time.perf_counter()
    stage, _ = s.curriculum.at(step)
    lr = losses.lr_at(step, cfg.max_steps, cfg.lr, cfg.warmup, cfg.min_lr_ratio)
    for group in s.opt.param_groups:
        group["lr"] = lr

    if buffer is None:
        prompts = s.sampler.draw(step, cfg.prompts_per_step)  # the same on every process
        buffer = collect(acc, s.backend, s.ref_model, prompts, step, cfg, s.autocast, s.engine)
        for b in buffer:
            set_advantages(b, cfg)  # within each group: (r - mean) / (std + eps)
        s.record.step(step + 1, buffer)  # the groups as data; the online state updated
    for b in buffer:
        if b.inputs is None:  # restored from a checkpoint: rebuild the processor batch
            b.inputs = s.prepare(b.examples)
    t_roll = time.perf_counter() - t0

    measure = cfg.grad_var_every > 0 and (step + 1) % cfg.grad_var_every == 0
    measure = measure and not distributed.is_fsdp(acc)  # not measured under FSDP
    outs, loss, units = accumulate(
        acc, s.wrapped, s.bare, buffer, step, cfg, s.autocast, measure, prepare=s.prepare
    )  # measured: one gradient unit per prompt
    grad_norm = float(acc.clip_grad_norm_(s.bare.parameters(), cfg.max_grad_norm))
    grad_var, grad_var_n = policy_gradient_variance(acc, units, grad_norm)
    if not np.isfinite(grad_norm):
        raise TrainingError(f"step {step + 1}: non-finite gradient norm ({grad_norm}) after all batches")
    s.opt.step()
    s.opt.zero_grad(set_to_none=True)
    batches = buffer
    if (step + 1) % cfg.num_iterations == 0:
        buffer = None  # spent: the next step samples afresh (and checkpoints carry none)
    if s.engine is not None and buffer is None and step + 1 < end:
        s.engine.sync(acc, s.wrapped)  # the next rollout samples with the weights just stepped
    dt = time.perf_counter() - t0
    metrics = {
        "step": step + 1,
        "stage": stage.index,
        "lr": lr,
        **step_metrics(acc, batches, outs, loss, cfg),
        **(mismatch_metrics(acc, batches, cfg) if s.engine is not None else {}),
        "grad_norm": grad_norm,
        "grad_var": grad_var,
        "grad_var_rel": grad_var / grad_norm**2 if grad_var is not None and grad_norm > 0 else None,
        "grad_var_n": grad_var_n,
        "samples_per_s": cfg.batch_size / dt,
        "rollout_s": t_roll,
        "update_s": dt - t_roll,
    }
    return metrics, buffer


def train_grpo(
    cfg: GRPOConfig,
    *,
    resume: bool = False,
    stop_at: int | None = None,
    log: Callable[[str], None] = print,
    progress: bool = True,
    console=None,
) -> RunResult:
    """Run (or resume) GRPO as ``cfg`` says. ``stop_at``: end this invocation after that step (a
    checkpoint is written) so that a later ``resume`` continues it."""
    hf_logging.disable_progress_bar()
    # DDP notes that one vision weight's gradient is not laid out like its bucket: harmless, and
    # printed on every backward otherwise.
    warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
    s, start, buffer = open_session(cfg, resume, log)
    cfg, acc, run_dir, main = s.cfg, s.acc, s.run_dir, s.acc.is_main_process

    end = cfg.max_steps if stop_at is None else max(start, min(cfg.max_steps, stop_at))
    metrics = open(run_dir / "metrics.jsonl", "a") if main else None
    bar = progress_bar(console, enabled=progress and main)
    task = bar.add_task("GRPO", total=cfg.max_steps, completed=start, info="")
    t_run, last = time.perf_counter(), {}
    try:
        with bar:
            for step in range(start, end):
                last, buffer = train_step(s, step, buffer, end)
                last["time_s"] = time.perf_counter() - t_run
                if main:
                    metrics.write(json.dumps(last) + "\n")
                    metrics.flush()
                    bar.update(task, completed=step + 1, info=summary_line(last, short=True))
                    if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.max_steps:
                        bar.console.print(
                            f"step {step + 1}/{cfg.max_steps} {summary_line(last)}", highlight=False
                        )
                if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == end:
                    states = [b.state() for b in buffer] if buffer is not None else None
                    save_checkpoint(
                        acc,
                        run_dir,
                        step + 1,
                        s.wrapped,
                        s.backend.processor,
                        s.opt,
                        s.sampler,
                        states,
                        cfg.keep_checkpoints,
                    )
                    s.record.fold(step + 1, config_toml(cfg), s.say)  # the record, queryable in `curate sql`
    except TrainingError as e:
        kept = checkpoints(run_dir)
        raise TrainingError(
            f"{e}; the last checkpoint {kept[-1] if kept else '(none yet)'} is kept"
        ) from None
    finally:
        if metrics is not None:
            metrics.close()
        if s.engine is not None:
            s.engine.close()

    # ---- the end: the final policy as a model folder, and the curves
    if end == cfg.max_steps and end > start:
        save_final(acc, s.wrapped, s.backend.processor, run_dir / "model")  # every process (FSDP gathers)
        if main:
            plot_metrics(run_dir / "metrics.jsonl", run_dir / "plots")
    if end == start:
        s.say(f"run {run_dir.name} is at step {start} of {cfg.max_steps}: nothing to do")
    acc.wait_for_everyone()
    return RunResult(run_dir, end, last, main)
