"""`train run`'s settings: ``GRPOConfig``, read from TOML and the CLI's flags (core/config.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core import config
from core.models.vllm_engine import ENGINES, MAX_TEMPERATURE
from train.losses import AGGREGATION, LEVELS, LOSS_TYPES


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
    # completions per generation call (a multiple of micro_batch_size); None: micro_batch_size. One
    # call over the step's prompts decodes them together and the reference pass batches alike (TRL's
    # generation_batch_size); the loss then runs micro-batch by micro-batch as before
    rollout_batch_size: int | None = None
    # rollouts
    group_size: int = 8
    max_new_tokens: int | None = None  # None: each micro-batch's answer budget (core/models/budget.py)
    temperature: float = 1.0  # the policy, old policy and reference log-probs are taken at it too
    top_p: float = 1.0  # only 1: the log-probs of a truncated distribution are not modelled
    # who samples: transformers (the trainer's own model) or vllm (a vLLM worker per process, given
    # the weights after each step; docs/scale-out.md "vLLM rollouts inside GRPO")
    engine: str = "transformers"
    # --engine vllm: the sampler/trainer mismatch weights min(exp(trainer - sampler), is_cap), per
    # token or per answer (TRL's vllm_importance_sampling_cap and token_ / sequence_truncate)
    is_cap: float = 3.0
    is_level: str = "token"
    vllm_gpu_memory: float = 0.3  # --engine vllm on GPUs: the share of the card the worker takes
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
    # grpo, bnpo, dapo, dr_grpo, gspo, cispo (train/losses.py); None: loss_level's (grpo / dapo)
    loss_type: str | None = None
    scale_rewards: bool = True  # divide by the group std (False: only centre, as Dr. GRPO)
    # bookkeeping
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 10
    grad_var_every: int = 10  # steps between policy-gradient variance estimates (0: never)
    precision: str = "auto"  # auto: bf16 autocast on CUDA, fp32 on CPU; or "fp32", "bf16"
    # the run's record and its online difficulty (train/online.py, docs/training.md "Online difficulty")
    record_rollouts: bool = True  # every trained group into workspace table train_rollouts
    curriculum: str = "offline"  # offline: the manifests' tiers; online: re-tiered from the run's groups
    retier_every: int = 0  # online: also re-tier every N steps (0: at stage boundaries only)
    online_ema: float = 0.5  # weight of the newest group in a sample's online statistics
    hysteresis: float = 0.05  # S_diff margin past a tier cut before a sample changes tier
    defer_after: int = 1  # online: groups in a row without signal before a sample is deferred
    defer_steps: int = 20  # online: steps a deferred sample sits out
    defer_cap: int = 3  # online: deferrals in a row at most; then it is drawn again as usual

    def __post_init__(self):
        p = []
        if bool(self.manifests) == bool(self.plan):
            p.append("give --manifest FILE (repeatable) or --plan plan.json (not both)")
        for name in (
            "max_steps",
            "batch_size",
            "micro_batch_size",
            "group_size",
            "max_new_tokens",
            "rollout_batch_size",
        ):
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
        if self.rollout_batch_size is not None and (
            self.rollout_batch_size % self.micro_batch_size or self.rollout_batch_size > self.batch_size
        ):
            p.append("rollout_batch_size must be a multiple of micro_batch_size and at most batch_size")
        if not self.lr > 0 or not 0 <= self.warmup < 1:
            p.append("lr must be > 0 and warmup in [0, 1)")
        if self.beta < 0 or self.epsilon <= 0 or (self.epsilon_high is not None and self.epsilon_high <= 0):
            p.append("beta must be >= 0 and the epsilons > 0")
        if self.loss_level not in LEVELS:
            p.append(f"loss_level must be one of {', '.join(LEVELS)}")
        if self.loss_type is not None and self.loss_type not in LOSS_TYPES:
            p.append(f"loss_type {self.loss_type!r}: choose one of {', '.join(LOSS_TYPES)}")
        elif (
            self.loss_type is not None
            and self.loss_level == "token"
            and AGGREGATION[self.loss_type] != "token"
        ):
            p.append(f"loss_type {self.loss_type} sets its own averaging: drop loss_level token")
        if self.loss_type == "dr_grpo" and self.max_new_tokens is None:
            p.append("loss_type dr_grpo divides by a constant answer length: give max_new_tokens")
        if self.curriculum not in ("offline", "online"):
            p.append(f"curriculum {self.curriculum!r}: choose offline or online")
        if self.curriculum == "online" and not self.record_rollouts:
            p.append("curriculum online needs record_rollouts (the state is what the groups recorded)")
        if self.retier_every < 0 or self.defer_after < 1 or self.defer_steps < 1 or self.defer_cap < 0:
            p.append("retier_every must be >= 0, defer_after and defer_steps >= 1, defer_cap >= 0")
        if not 0 < self.online_ema <= 1 or self.hysteresis < 0:
            p.append("online_ema must lie in (0, 1] and hysteresis be >= 0")
        if self.precision not in ("auto", "fp32", "bf16"):
            p.append("precision must be auto, fp32 or bf16")
        if not self.temperature > 0:
            p.append("temperature must be > 0 (GRPO needs varied answers)")
        if self.engine not in ENGINES:
            p.append(f"engine {self.engine!r}: choose one of {', '.join(ENGINES)}")
        if self.engine == "vllm" and self.temperature > MAX_TEMPERATURE:
            p.append(f"engine vllm samples at temperature up to {MAX_TEMPERATURE} (vLLM's range)")
        if not self.is_cap > 0 or self.is_level not in ("token", "sequence"):
            p.append("is_cap must be > 0 and is_level token or sequence")
        if not 0 < self.vllm_gpu_memory < 1:
            p.append("vllm_gpu_memory must lie in (0, 1)")
        if self.top_p != 1:
            p.append(
                f"top_p {self.top_p}: train run samples from the full distribution (top_p 1); the ratio "
                "and KL would need the log-probs of the truncated one, which are not modelled (use temperature)"
            )
        if p:
            raise ValueError("; ".join(p))

    @property
    def objective(self) -> str:
        """The loss type the run trains with (``loss_type``, or ``loss_level``'s grpo / dapo)."""
        return self.loss_type or ("grpo" if self.loss_level == "sequence" else "dapo")

    @property
    def prompts_per_step(self) -> int:
        return self.batch_size // self.group_size

    @property
    def prompts_per_micro(self) -> int:
        return self.micro_batch_size // self.group_size

    @property
    def prompts_per_rollout(self) -> int:
        return (self.rollout_batch_size or self.micro_batch_size) // self.group_size


def load_config(path: str | Path | None = None, base: GRPOConfig | None = None, **overrides) -> GRPOConfig:
    """``base`` (default: the defaults) updated by a TOML file's keys (flat or a ``[grpo]`` table),
    then by ``overrides`` whose value is not None (the flags the user gave)."""
    # plan "": the CLI's "no plan" (a --manifest replaces a saved plan)
    return config.load_config(GRPOConfig, path, base, table="grpo", blank_is_none=("plan",), **overrides)


def config_toml(cfg: GRPOConfig) -> str:
    """The resolved config as TOML that ``load_config`` reads back (None values are left out)."""
    return config.config_toml(cfg, "resolved `train run` config; rerun with --config this-file")
