"""`train run`: GRPO on curated manifests. One loop: rollout -> reward -> advantage -> loss -> step.

Each step draws ``batch_size / group_size`` prompts from the curriculum (train/curriculum.py),
samples ``group_size`` answers per prompt from the current policy (shared prefix: the image is
encoded and the prompt prefilled once per prompt), scores every answer with the reward scoring
uses (``curate.rewards.score_answer``: alpha * IoU + beta * format, through the model adapter's
coordinate map), standardises rewards within each group, and takes one AdamW step on the clipped
importance-ratio objective with a k3 KL penalty to the frozen starting model (train/losses.py).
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

Metrics (one line per step; sums over micro-batches and processes before dividing):
reward / iou / format (means over the step's completions), reward_std (mean within-group std), kl
(mean k3 per token, null when beta = 0), clip_frac (share of tokens whose gradient the clip
removes), grad_norm (before clipping), grad_var (every ``grad_var_every`` steps, null between: the
policy-gradient variance, i.e. the variance across the step's micro-batches, over every process, of
each one's estimate of the step's gradient, summed over parameters; see
``losses.gradient_variance``), grad_var_rel (grad_var / grad_norm^2: the same, relative to the
step's squared gradient), zero_spread (share of groups with no reward spread), completion_len,
truncated (share cut at max_new_tokens), loss, lr, stage, samples_per_s
(completions / s), rollout_s, update_s, time_s.

Precision: the policy keeps float32 master weights; on CUDA its forwards run under bfloat16
autocast (pure bf16 weights would round away the paper's 5e-7 updates: bf16 has 8 bits of
mantissa). The reference model is never updated; it is loaded and run exactly like the policy
(float32 weights, the same autocast), so that the KL at step 0, with identical weights, is 0.

Deliberately left out: vLLM generation, LoRA, gradient checkpointing, sequence packing, entropy
bonuses and the other loss variants of TRL (DAPO-style token averaging and the higher upper clip
are here, as options).
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import hashlib
import json
import os
import random
import shutil
import time
import tomllib
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from curate.models.budget import batch_budget
from curate.models.sampling import prefix_logprobs  # the policy forward (shared-prefix teacher forcing)
from curate.rewards import score_answer
from train import losses
from train.common import lr_at, requests_for
from train.curriculum import Curriculum, CurriculumSampler, load_curriculum
from train.data import Example


class TrainingError(Exception):
    """A run that cannot go on (non-finite loss, a failed rollout): one line naming step and batch."""


# ----------------------------------------------------------------------------------------------
# config
@dataclass(frozen=True)
class GRPOConfig:
    """Every knob of a run. Defaults are the paper's (AdamW, lr 5e-7, 32 completions a step, 5,000
    steps, 10% warm-up then cosine, G = 8) and GRPO's usual ones where the paper is silent (KL
    beta 0.04 as in DeepSeekMath and TRL before 0.19, epsilon 0.2, grad-norm clip 1.0)."""

    # what to train on
    model: str = "base"
    manifests: tuple[str, ...] = ()
    plan: str | None = None
    run_id: str | None = None
    runs_dir: str = "workspace/runs"
    trust_remote_code: bool = False
    # optimisation
    max_steps: int = 5000
    lr: float = 5e-7
    warmup: float = 0.1
    min_lr_ratio: float = 0.0
    weight_decay: float = 0.0
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    max_grad_norm: float = 1.0
    batch_size: int = 32  # completions per optimizer step, all processes together
    micro_batch_size: int = 8  # completions per forward; fewer than batch_size = gradient accumulation
    # rollouts
    group_size: int = 8
    max_new_tokens: int | None = None  # None: each micro-batch's answer budget (curate/models/budget.py)
    temperature: float = 1.0  # the policy, old policy and reference log-probs are taken at it too
    top_p: float = 1.0  # only 1: the log-probs of a truncated distribution are not modelled
    # reward = iou_weight * IoU + format_weight * format (the paper's alpha and beta)
    iou_weight: float = 1.0
    format_weight: float = 1.0
    # objective
    beta: float = 0.04  # KL coefficient (DeepSeekMath's; TRL 1.16 defaults to 0); 0: no reference model
    kl_ratio: bool = False  # weigh the KL term by the ratio (TRL 1.16's use_bias_correction_kl), see losses
    epsilon: float = 0.2
    epsilon_high: float | None = None  # None: symmetric clip
    num_iterations: int = 1
    loss_level: str = "sequence"  # or "token"
    scale_rewards: bool = True  # divide by the group std (False: only centre, as Dr. GRPO)
    # bookkeeping
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 10
    grad_var_every: int = 10  # steps between policy-gradient variance estimates (0: never)
    precision: str = "auto"  # auto: bf16 autocast on CUDA, fp32 on CPU; or "fp32", "bf16"

    def __post_init__(self):
        p = []
        if bool(self.manifests) == bool(self.plan):
            p.append("give --manifest FILE (repeatable) or --plan plan.json (not both)")
        for name in ("max_steps", "batch_size", "micro_batch_size", "group_size", "max_new_tokens"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                p.append(f"{name} must be >= 1")
        for name in ("num_iterations", "checkpoint_every", "keep_checkpoints", "log_every"):
            if getattr(self, name) < 1:
                p.append(f"{name} must be >= 1")
        if self.grad_var_every < 0:
            p.append("grad_var_every must be >= 0 (0: never)")
        if self.group_size < 2:
            p.append("group_size must be >= 2 (advantages compare answers within a group)")
        if self.batch_size % self.group_size or self.micro_batch_size % self.group_size:
            p.append(f"batch_size and micro_batch_size must be multiples of group_size {self.group_size}")
        if self.micro_batch_size > self.batch_size:
            p.append("micro_batch_size cannot exceed batch_size")
        if not self.lr > 0 or not 0 <= self.warmup < 1:
            p.append("lr must be > 0 and warmup in [0, 1)")
        if self.beta < 0 or self.epsilon <= 0 or (self.epsilon_high is not None and self.epsilon_high <= 0):
            p.append("beta must be >= 0 and the epsilons > 0")
        if self.loss_level not in losses.LEVELS:
            p.append(f"loss_level must be one of {', '.join(losses.LEVELS)}")
        if self.precision not in ("auto", "fp32", "bf16"):
            p.append("precision must be auto, fp32 or bf16")
        if not self.temperature > 0:
            p.append("temperature must be > 0 (GRPO needs varied answers)")
        if self.top_p != 1:
            p.append(
                f"top_p {self.top_p}: train run samples from the full distribution (top_p 1); the ratio "
                "and KL would need the log-probs of the truncated one, which are not modelled (use temperature)"
            )
        if p:
            raise ValueError("; ".join(p))

    @property
    def prompts_per_step(self) -> int:
        return self.batch_size // self.group_size


_TUPLES = {f.name for f in dataclasses.fields(GRPOConfig) if "tuple" in str(f.type)}


def load_config(path: str | Path | None = None, base: GRPOConfig | None = None, **overrides) -> GRPOConfig:
    """``base`` (default: the defaults) updated by a TOML file's keys, then by ``overrides`` whose
    value is not None (the flags the user gave)."""
    values = asdict(base) if base is not None else {}
    if path is not None:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{path}: not a readable TOML config: {e}") from None
        data = data.get("grpo", data)  # a [grpo] table or flat keys
        known = {f.name for f in dataclasses.fields(GRPOConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown config keys {', '.join(unknown)}")
        values.update(data)
    values.update({k: v for k, v in overrides.items() if v is not None})
    if values.get("plan") == "":  # the CLI's "no plan" (a --manifest replaces a saved plan)
        values["plan"] = None
    for k in _TUPLES & set(values):
        values[k] = tuple(str(x) for x in values[k]) if not isinstance(values[k], str) else (values[k],)
    try:
        return GRPOConfig(**values)
    except TypeError as e:
        raise ValueError(f"bad config: {e}") from None


def config_toml(cfg: GRPOConfig) -> str:
    """The resolved config as TOML that ``load_config`` reads back (None values are left out)."""
    lines = ["# resolved `train run` config; rerun with --config this-file"]
    for k, v in asdict(cfg).items():
        if v is None:
            continue
        lines.append(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# rollout
@dataclass
class RolloutBatch:
    """One micro-batch of B prompts x G answers, rows prompt-major (b * G + g).

    examples:  B manifest rows
    tokens:    [B*G, T] int64 completion ids, right-padded; mask [B*G, T] bool (EOS included)
    finished:  [B*G] bool, ended with EOS
    rewards, iou, fmt: [B, G] float32 (reward is NaN for an unscorable answer)
    advantages: [B*G] float32; zero_spread: [B] bool
    ref_logp:  [B*G, T] reference log-probs (None when beta = 0)
    old_logp:  [B*G, T] the sampling policy's log-probs, filled by the first update when reused
    inputs:    the processor batch (not checkpointed: rebuilt from the examples)
    """

    examples: list[Example]
    tokens: torch.Tensor
    mask: torch.Tensor
    finished: torch.Tensor
    rewards: torch.Tensor
    iou: torch.Tensor
    fmt: torch.Tensor
    advantages: torch.Tensor
    zero_spread: torch.Tensor
    ref_logp: torch.Tensor | None = None
    old_logp: torch.Tensor | None = None
    inputs: Any = field(default=None, repr=False)

    _TENSORS = ("tokens", "mask", "finished", "rewards", "iou", "fmt", "advantages", "zero_spread", "ref_logp", "old_logp")  # fmt: skip

    def state(self) -> dict:
        d = {k: getattr(self, k) for k in self._TENSORS}
        d = {k: (v.cpu() if v is not None else None) for k, v in d.items()}
        return {"examples": [asdict(e) for e in self.examples], **d}

    @classmethod
    def from_state(cls, d: dict, device) -> RolloutBatch:
        t = {k: (d[k].to(device) if d[k] is not None else None) for k in cls._TENSORS}
        return cls(examples=[Example(**e) for e in d["examples"]], **t)


def generation_seed(seed: int, step: int, index: int) -> int:
    """A 63-bit seed per (run seed, step, prompt position in the global batch): the answers of a
    step do not depend on how prompts are split over processes or on a resume in between."""
    h = hashlib.sha256(f"grpo\x1e{seed}\x1e{step}\x1e{index}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


def score_group(
    backend, example: Example, token_rows: list[list[int]], finished: list[bool], input_size, cfg
):
    """Rewards, IoU and format of one prompt's answers, with the reward code scoring uses."""
    to_pixels = backend.adapter.pixel_mapper((example.width, example.height), input_size)
    gt = np.asarray(example.boxes, dtype=np.float64).reshape(-1, 4)
    out = []
    for ids, fin in zip(token_rows, finished, strict=True):
        text = backend.tokenizer.decode(ids[:-1] if fin and ids else ids, skip_special_tokens=False)
        s = score_answer(
            text, gt, example.width, example.height, to_pixels=to_pixels,
            alpha=cfg.iou_weight, beta=cfg.format_weight,
        )  # fmt: skip
        out.append((s.reward, s.iou, s.format))
    return out


def rollout(
    backend, ref_model, examples: list[Example], step: int, first_index: int, cfg, autocast
) -> RolloutBatch:
    """Sample G answers per prompt from the policy, score them, standardise within each group."""
    from curate.models.sampling import sample

    model, device, g = backend.model, backend.device, cfg.group_size
    requests = requests_for(examples)
    inputs, sizes = backend.prepare(requests)
    budget = batch_budget(backend, requests, cfg.max_new_tokens)  # enough for every prompt's targets
    gens = [
        torch.Generator(device=device).manual_seed(generation_seed(cfg.seed, step, first_index + i))
        for i in range(len(examples))
    ]
    model.eval()
    with autocast():
        roll = sample(
            model, inputs, g, max_new_tokens=budget, temperature=cfg.temperature,
            top_p=cfg.top_p, generator=gens, eos_token_ids=backend.eos_ids,
            suppress_token_ids=backend.suppress_ids, pad_token_id=backend.pad_id,
        )  # fmt: skip
    model.train()
    ids, fin = roll.token_lists(), roll.finished.tolist()
    scored = [
        score_group(backend, ex, ids[b * g : (b + 1) * g], fin[b * g : (b + 1) * g], sizes[b], cfg)
        for b, ex in enumerate(examples)
    ]
    stats = torch.tensor(scored, dtype=torch.float32)  # [B, G, 3]
    rewards = stats[..., 0]  # [B, G]
    adv, zero = losses.group_advantages(rewards, scale=cfg.scale_rewards)  # [B, G], [B]
    ref_logp = None
    if ref_model is not None:
        with torch.no_grad(), autocast():
            ref_logp = prefix_logprobs(
                ref_model, inputs, roll.tokens, roll.mask, g, temperature=cfg.temperature
            )  # [B*G, T]
    return RolloutBatch(
        examples=list(examples), tokens=roll.tokens, mask=roll.mask, finished=roll.finished,
        rewards=rewards.to(device), iou=stats[..., 1].to(device), fmt=stats[..., 2].to(device),
        advantages=adv.reshape(-1).to(device), zero_spread=zero.to(device), ref_logp=ref_logp, inputs=inputs,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
# loss
def grpo_loss(
    model, batch: RolloutBatch, cfg: GRPOConfig, normaliser: float, autocast, call=None
) -> losses.LossOut:
    """The micro-batch's share of the step's loss (its sum / the whole batch's count). Log-probs
    are those of the distribution that sampled: logits / temperature, like the reference's."""
    with autocast():
        logp = prefix_logprobs(
            model, batch.inputs, batch.tokens, batch.mask, cfg.group_size, call, temperature=cfg.temperature
        )  # [B*G, T]
    if cfg.num_iterations > 1 and batch.old_logp is None:
        batch.old_logp = logp.detach()  # first use: the weights that sampled are the weights here
    old = batch.old_logp if batch.old_logp is not None else logp.detach()
    return losses.grpo_loss(
        logp, old, batch.ref_logp, batch.advantages, batch.mask, eps_low=cfg.epsilon,
        eps_high=cfg.epsilon_high, beta=cfg.beta, level=cfg.loss_level, normaliser=normaliser,
        kl_ratio=cfg.kl_ratio,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
# checkpoints
STATE = "trainer_state.json"


def _rng_state() -> dict:
    py = random.getstate()
    d = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [x.tolist() if isinstance(x, np.ndarray) else x for x in np.random.get_state()],
        "torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
    }
    if torch.cuda.is_available():
        d["cuda"] = base64.b64encode(torch.cuda.get_rng_state().numpy().tobytes()).decode()
    return d


def _set_rng_state(d: dict) -> None:
    random.setstate((d["python"][0], tuple(d["python"][1]), d["python"][2]))
    kind, keys, pos, has_gauss, cached = d["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.frombuffer(bytearray(base64.b64decode(d["torch"])), dtype=torch.uint8))
    if "cuda" in d and torch.cuda.is_available():
        torch.cuda.set_rng_state(torch.frombuffer(bytearray(base64.b64decode(d["cuda"])), dtype=torch.uint8))


def checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoints, oldest first (a folder is complete once its state file exists)."""
    root = run_dir / "checkpoints"
    # exactly step-<digits>: a step-N.tmp folder left by a kill between its state file and the
    # rename is not a checkpoint (and its name does not parse as a step)
    found = [
        p
        for p in (root.glob("step-*") if root.is_dir() else [])
        if p.name[5:].isdigit() and p.is_dir() and (p / STATE).is_file()
    ]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def save_checkpoint(acc, run_dir: Path, step: int, model, backend, opt, sampler, buffer, keep: int) -> Path:
    """Model (safetensors), processor, optimizer, step, sampler and every process's RNG and rollout
    buffer, written to a temporary folder that is renamed into place: a crash mid-save leaves the
    previous checkpoint as the latest."""
    final = run_dir / "checkpoints" / f"step-{step:06d}"
    tmp = final.with_name(final.name + ".tmp")
    if acc.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    acc.wait_for_everyone()
    rank = acc.process_index
    (tmp / f"rng-{rank}.json").write_text(json.dumps(_rng_state()))
    if buffer is not None:
        torch.save([b.state() for b in buffer], tmp / f"buffer-{rank}.pt")
    acc.wait_for_everyone()
    if acc.is_main_process:
        acc.unwrap_model(model).save_pretrained(tmp / "model", safe_serialization=True)
        backend.processor.save_pretrained(tmp / "model")
        torch.save(opt.state_dict(), tmp / "optimizer.pt")
        state = {
            "step": step,
            "sampler": sampler.state(),
            "world_size": acc.num_processes,
            "saved_at": _now(),
        }
        (tmp / STATE).write_text(json.dumps(state))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        for old in checkpoints(run_dir)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    acc.wait_for_everyone()
    return final


def load_checkpoint(acc, ckpt: Path, opt, sampler, device) -> tuple[int, list[RolloutBatch] | None]:
    state = json.loads((ckpt / STATE).read_text())
    if state["world_size"] != acc.num_processes:
        raise ValueError(
            f"{ckpt} was written by {state['world_size']} processes; resume it with as many "
            f"(this run has {acc.num_processes})"
        )
    opt.load_state_dict(torch.load(ckpt / "optimizer.pt", map_location=device, weights_only=True))
    sampler.load_state(state["sampler"])
    _set_rng_state(json.loads((ckpt / f"rng-{acc.process_index}.json").read_text()))
    buf_path = ckpt / f"buffer-{acc.process_index}.pt"
    buffer = None
    if buf_path.is_file():
        buffer = [
            RolloutBatch.from_state(d, device)
            for d in torch.load(buf_path, map_location=device, weights_only=True)
        ]
    return int(state["step"]), buffer


def find_resumable(runs_dir: str | Path, run_id: str | None) -> Path:
    """The run to resume: ``run_id``'s folder, or the most recent run with a checkpoint."""
    root = Path(runs_dir)
    if run_id is not None:
        run = root / run_id
        if not checkpoints(run):
            raise ValueError(f"run {run_id} has no checkpoint to resume from ({run})")
        return run
    runs = (
        [p for p in root.glob("*") if (p / "config.toml").is_file() and checkpoints(p)]
        if root.is_dir()
        else []
    )
    if not runs:
        raise ValueError(f"no run with a checkpoint under {root} to resume")
    return max(runs, key=lambda p: (checkpoints(p)[-1] / STATE).stat().st_mtime)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------------------------
# metrics
TIME_KEYS = ("samples_per_s", "rollout_s", "update_s", "time_s")  # differ between identical runs


def step_metrics(
    acc, buffer: list[RolloutBatch], outs: list[losses.LossOut], loss: float, cfg
) -> dict[str, Any]:
    """Batch-wide statistics, summed over micro-batches and processes before dividing."""
    dev = buffer[0].tokens.device
    s = torch.zeros(16, dtype=torch.float64, device=dev)
    for b, o in zip(buffer, outs, strict=True):
        fin = torch.isfinite(b.rewards)
        s[0] += b.rewards[fin].sum()
        s[1] += fin.sum()
        s[2] += b.iou.sum()
        s[3] += b.fmt.sum()
        s[4] += b.rewards.numel()
        s[5] += b.zero_spread.sum()
        s[6] += b.zero_spread.numel()
        r = torch.where(fin, b.rewards, torch.nan)
        s[7] += torch.nan_to_num(r.std(-1), nan=0.0).sum()  # per-group reward std
        s[8] += o.kl_sum
        s[9] += o.clipped_sum
        s[10] += o.n_tokens
        s[13] += b.finished.logical_not().sum()
    s[14] = loss
    s = acc.reduce(s, reduction="sum") if acc.num_processes > 1 else s
    s = s.tolist()
    n, groups, toks = s[4], s[6], max(s[10], 1.0)
    return {
        "reward": s[0] / max(s[1], 1.0),
        "reward_std": s[7] / groups,
        "iou": s[2] / n,
        "format": s[3] / n,
        "kl": s[8] / toks if cfg.beta > 0 else None,
        "clip_frac": s[9] / toks,
        "zero_spread": s[5] / groups,
        "completion_len": s[10] / n,
        "truncated": s[13] / n,
        "loss": s[14],
    }


# ----------------------------------------------------------------------------------------------
# the recipe
def build_curriculum(cfg: GRPOConfig) -> Curriculum:
    return load_curriculum(cfg.plan, cfg.manifests, cfg.max_steps)  # the SFT baseline reads it alike


def _agree(acc, bad: bool) -> bool:
    """Whether any process hit a problem (every process must stop together, or the others hang)."""
    if acc.num_processes == 1:
        return bad
    t = torch.tensor([1.0 if bad else 0.0], device=acc.device)
    return bool(acc.reduce(t, reduction="sum").item() > 0)


def collect(acc, backend, ref_model, prompts: list[Example], step: int, cfg, autocast) -> list[RolloutBatch]:
    """This process's share of the step's prompts, rolled out one micro-batch at a time."""
    per_rank = len(prompts) // acc.num_processes
    first = acc.process_index * per_rank
    mine = prompts[first : first + per_rank]
    k = cfg.micro_batch_size // cfg.group_size
    out, failure = [], None
    for i in range(0, per_rank, k):
        try:
            out.append(rollout(backend, ref_model, mine[i : i + k], step, first + i, cfg, autocast))
        except (RuntimeError, ValueError) as e:  # e.g. NaN probabilities in torch.multinomial
            failure = f"step {step + 1} batch {i // k + 1}: rollout failed: {_line(e)}"
            break
    if _agree(acc, failure is not None):
        raise TrainingError(failure or f"step {step + 1}: a rollout failed on another process")
    return out


def accumulate(acc, wrapped, bare, buffer: list[RolloutBatch], step: int, cfg, autocast, measure=False):
    """Loss and backward over the micro-batches, the gradient synchronised on the last one.

    Each micro-batch divides its sum by the count of the whole step (all micro-batches, all
    processes), so the accumulated gradient is exactly that of the step's mean.

    ``measure``: also return the sum over this process's micro-batches of ||g_m||^2, g_m being the
    gradient micro-batch m added (for ``losses.gradient_variance``; None otherwise). It costs one
    gradient-sized buffer. Every micro-batch then runs unsynchronised and the processes' gradients
    are averaged at the end, as DDP would have: DDP's own averaging, during the last backward,
    would mix that micro-batch's gradient with the other processes' before it could be measured.
    """
    world = acc.num_processes
    count = float(sum(losses.masked_sum_and_count(b.mask.float(), b.mask, cfg.loss_level)[1] for b in buffer))
    if world > 1:
        count = float(acc.reduce(torch.tensor([count], device=acc.device), reduction="sum").item())
    normaliser = count / world  # DDP averages the processes' gradients: undo its division
    outs, total = [], 0.0
    params = [p for p in bare.parameters() if p.requires_grad]
    before = [torch.zeros_like(p) for p in params] if measure else []  # the gradient so far
    unit_sq = torch.zeros((), dtype=torch.float64, device=acc.device)
    for m, batch in enumerate(buffer):
        sync = m == len(buffer) - 1 and not measure
        with contextlib.nullcontext() if sync else acc.no_sync(wrapped):
            out = grpo_loss(bare, batch, cfg, normaliser, autocast, call=wrapped)
            bad = not bool(torch.isfinite(out.loss))
            if _agree(acc, bad):
                where = f"batch {m + 1}" if bad else "a batch of another process"
                ids = ", ".join(e.sample_id for e in batch.examples)
                raise TrainingError(
                    f"step {step + 1} {where}: non-finite loss ({out.loss.item()}) on samples {ids}"
                )
            out.loss.backward()
        if measure:
            unit_sq += _gradient_change(params, before)
        outs.append(out)
        total += out.loss.item() / world
    if measure and world > 1:
        _average_gradients(params, world)
    return outs, total, (float(unit_sq) if measure else None)


@torch.no_grad()
def _gradient_change(params: list[torch.Tensor], before: list[torch.Tensor]) -> torch.Tensor:
    """||grad - before||^2 over every parameter (float64); ``before`` becomes the gradient."""
    sq = torch.zeros((), dtype=torch.float64, device=before[0].device if before else None)
    for p, b in zip(params, before, strict=True):
        if p.grad is None:
            continue  # no gradient yet: nothing added since ``before`` (zeros)
        sq += torch.linalg.vector_norm(p.grad - b, dtype=torch.float64).square()
        b.copy_(p.grad)
    return sq


@torch.no_grad()
def _average_gradients(params: list[torch.Tensor], world: int) -> None:
    """What DDP does to the gradients, by hand: their mean over the processes."""
    import torch.distributed as dist

    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad)
        p.grad.div_(world)


@dataclass
class RunResult:
    run_dir: Path
    steps_done: int
    last: dict[str, Any]  # the last step's metrics ({} when nothing ran)
    main: bool = True  # this is process 0 (the one that reports)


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
    from accelerate import Accelerator
    from accelerate.utils import broadcast_object_list
    from transformers.utils import logging as hf_logging

    from curate.models.backend import BackendError, TransformersBackend, load_backend

    hf_logging.disable_progress_bar()
    # DDP notes that one vision weight's gradient is not laid out like its bucket: harmless, and
    # printed on every backward otherwise.
    warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
    # cpu= when there is no GPU: `accelerate launch --multi_gpu` then runs gloo processes on CPU.
    acc = Accelerator(cpu=not torch.cuda.is_available())
    rank, world, main = acc.process_index, acc.num_processes, acc.is_main_process
    say = log if main else (lambda *_: None)
    if cfg.prompts_per_step % world or (cfg.prompts_per_step // world) % (
        cfg.micro_batch_size // cfg.group_size
    ):
        raise ValueError(
            f"{cfg.prompts_per_step} prompts a step (batch_size {cfg.batch_size} / group_size {cfg.group_size}) "
            f"must split evenly over {world} processes into micro-batches of {cfg.micro_batch_size // cfg.group_size}"
        )

    # ---- data first: a bad manifest fails before any model loads
    curriculum = build_curriculum(cfg)

    # ---- run folder: process 0 names it, the others follow
    names = [cfg.run_id or datetime.now().strftime("grpo-%Y%m%d-%H%M%S")]
    if world > 1:
        broadcast_object_list(names, from_process=0)
    run_dir = Path(cfg.runs_dir) / names[0]
    latest = checkpoints(run_dir)[-1] if resume and checkpoints(run_dir) else None
    if resume and latest is None:
        raise ValueError(f"run {names[0]} has no checkpoint to resume from")
    if not resume and (run_dir / "metrics.jsonl").exists():
        raise ValueError(f"run {names[0]} exists ({run_dir}): pass --resume, or another --run-id")
    cfg = dataclasses.replace(cfg, run_id=names[0])

    # ---- models: the policy (float32 master weights) and the frozen reference
    device = acc.device
    use_bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and device.type == "cuda")

    def autocast():
        return torch.autocast(device.type, dtype=torch.bfloat16) if use_bf16 else contextlib.nullcontext()

    # one way to load both: dtype "auto" would give the reference bfloat16 weights on CUDA, and a
    # KL that is not 0 at step 0 although the weights are the same
    kw = dict(trust_remote_code=cfg.trust_remote_code, device=str(device), dtype="float32")
    backend = load_backend(str(latest / "model") if latest is not None else cfg.model, **kw)
    if not isinstance(backend, TransformersBackend):
        raise BackendError("train run needs a transformers model (the fake backend cannot be trained)")
    ref_model = None
    if cfg.beta > 0:  # the model the run started from, also when resuming
        ref_model = load_backend(cfg.model, **kw).model.eval().requires_grad_(False)
    bare = backend.model.train()
    opt = torch.optim.AdamW(
        [p for p in bare.parameters() if p.requires_grad], lr=cfg.lr,
        betas=(cfg.adam_beta1, cfg.adam_beta2), weight_decay=cfg.weight_decay,
    )  # fmt: skip
    wrapped = acc.prepare(bare)  # DDP under `accelerate launch`, the model itself otherwise
    sampler = CurriculumSampler(curriculum, cfg.seed)

    # ---- state: fresh, or the checkpoint's
    torch.manual_seed(cfg.seed + rank)
    np.random.seed(cfg.seed + rank)
    random.seed(cfg.seed + rank)
    start, buffer = 0, None
    if latest is not None:
        start, buffer = load_checkpoint(acc, latest, opt, sampler, device)
        say(f"resumed {run_dir.name} from {latest.name} (step {start})")
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.toml").write_text(config_toml(cfg))
        (run_dir / "curriculum.json").write_text(json.dumps(curriculum.describe(), indent=2, default=str))
        path = run_dir / "metrics.jsonl"
        kept = path.read_text().splitlines() if resume and path.exists() else []
        kept = [
            x for x in kept if x.strip() and json.loads(x)["step"] <= start
        ]  # lines after the checkpoint go
        path.write_text("".join(x + "\n" for x in kept))
    acc.wait_for_everyone()
    for note in curriculum.notes:
        say(f"note: {note}")

    # ---- the loop: rollout -> reward -> advantage -> loss -> step
    end = cfg.max_steps if stop_at is None else max(start, min(cfg.max_steps, stop_at))
    metrics = open(run_dir / "metrics.jsonl", "a") if main else None
    bar = _progress(console, enabled=progress and main)
    task = bar.add_task("GRPO", total=cfg.max_steps, completed=start, info="")
    t_run, last = time.perf_counter(), {}
    try:
        with bar:
            for step in range(start, end):
                t0 = time.perf_counter()
                stage, _ = curriculum.at(step)
                lr = lr_at(step, cfg.max_steps, cfg.lr, cfg.warmup, cfg.min_lr_ratio)
                for group in opt.param_groups:
                    group["lr"] = lr

                # rollout -> reward -> advantage, a fresh batch every num_iterations steps
                if buffer is None:
                    prompts = sampler.draw(step, cfg.prompts_per_step)  # the same on every process
                    buffer = collect(acc, backend, ref_model, prompts, step, cfg, autocast)
                for b in buffer:
                    if b.inputs is None:  # restored from a checkpoint: rebuild the processor batch
                        b.inputs, _ = backend.prepare(requests_for(b.examples))
                t_roll = time.perf_counter() - t0

                # loss -> backward -> clipped AdamW step
                measure = cfg.grad_var_every > 0 and (step + 1) % cfg.grad_var_every == 0
                outs, loss, unit_sq = accumulate(acc, wrapped, bare, buffer, step, cfg, autocast, measure)
                grad_norm = float(acc.clip_grad_norm_(bare.parameters(), cfg.max_grad_norm))
                grad_var = None
                if unit_sq is not None:  # the policy-gradient variance over the step's micro-batches
                    if world > 1:
                        t = torch.tensor([unit_sq], dtype=torch.float64, device=device)
                        unit_sq = float(acc.reduce(t, reduction="sum").item())
                    grad_var = losses.gradient_variance(unit_sq, len(buffer) * world, grad_norm**2, 1 / world)
                if not np.isfinite(grad_norm):
                    raise TrainingError(
                        f"step {step + 1}: non-finite gradient norm ({grad_norm}) after all batches"
                    )
                opt.step()
                opt.zero_grad(set_to_none=True)
                batches = buffer
                if (step + 1) % cfg.num_iterations == 0:
                    buffer = None  # spent: the next step samples afresh (and checkpoints carry none)

                # metrics, progress, checkpoint
                dt = time.perf_counter() - t0
                last = {
                    "step": step + 1, "stage": stage.index, "lr": lr,
                    **step_metrics(acc, batches, outs, loss, cfg), "grad_norm": grad_norm, "grad_var": grad_var,
                    "grad_var_rel": grad_var / grad_norm**2 if grad_var is not None and grad_norm > 0 else None,
                    "samples_per_s": cfg.batch_size / dt, "rollout_s": t_roll, "update_s": dt - t_roll,
                    "time_s": time.perf_counter() - t_run,
                }  # fmt: skip
                if main:
                    metrics.write(json.dumps(last) + "\n")
                    metrics.flush()
                    bar.update(task, completed=step + 1, info=_summary(last, short=True))
                    if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.max_steps:
                        bar.console.print(
                            f"step {step + 1}/{cfg.max_steps} {_summary(last)}", highlight=False
                        )
                if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == end:
                    save_checkpoint(
                        acc, run_dir, step + 1, wrapped, backend, opt, sampler, buffer, cfg.keep_checkpoints
                    )
    except TrainingError as e:
        kept = checkpoints(run_dir)
        raise TrainingError(
            f"{e}; the last checkpoint {kept[-1] if kept else '(none yet)'} is kept"
        ) from None
    finally:
        if metrics is not None:
            metrics.close()

    # ---- the end: the final policy as a model folder, and the curves
    if end == cfg.max_steps and end > start and main:
        final = run_dir / "model"
        shutil.rmtree(final, ignore_errors=True)
        acc.unwrap_model(wrapped).save_pretrained(final, safe_serialization=True)
        backend.processor.save_pretrained(final)
        from train.plots import plot_metrics

        plot_metrics(run_dir / "metrics.jsonl", run_dir / "plots")
    if end == start:
        say(f"run {run_dir.name} is at step {start} of {cfg.max_steps}: nothing to do")
    acc.wait_for_everyone()
    return RunResult(run_dir, end, last, main)


def _line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _summary(m: dict[str, Any], short: bool = False) -> str:
    kl = "-" if m.get("kl") is None else f"{m['kl']:.4f}"
    if short:  # the progress bar's line
        return f"reward {m['reward']:.3f} iou {m['iou']:.3f} kl {kl}"
    return (
        f"reward {m['reward']:.3f} iou {m['iou']:.3f} fmt {m['format']:.2f} kl {kl} "
        f"clip {m['clip_frac']:.3f} zero {m['zero_spread']:.2f} {m['samples_per_s']:.1f} samples/s"
    )


def _progress(console, enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"), console=console, disable=not enabled, transient=False,
    )  # fmt: skip
