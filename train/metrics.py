"""`train run`'s metrics: a step's sums by name, reduced over processes, and the progress line.

Metrics (one line per step; sums over micro-batches and processes before dividing):
reward / iou / format (means over the step's completions), reward_std (mean within-group std), kl
(mean k3 per token, null when beta = 0), clip_frac (share of tokens whose gradient the clip
removes), grad_norm (before clipping), grad_var (every ``grad_var_every`` steps, null between: the
policy-gradient variance, i.e. the variance across the step's prompts, over every process, of each
prompt's estimate of the step's gradient, summed over parameters: the trace of their covariance; see
``losses.gradient_variance``), grad_var_rel (grad_var / grad_norm^2: the same, relative to the
squared norm of their mean, the step's gradient), grad_var_n (the number of estimates), zero_spread (share of groups with no reward spread), completion_len,
truncated (share cut at max_new_tokens), loss, lr, stage, samples_per_s
(completions / s), rollout_s, update_s, time_s.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from train import losses

TIME_KEYS = ("samples_per_s", "rollout_s", "update_s", "time_s")  # differ between identical runs


@dataclass
class StepSums:
    """A step's sums over its micro-batches (``RolloutBatch`` and ``LossOut`` each) and processes,
    by name; the metrics divide them."""

    reward: float = 0.0  # over answers with a finite reward
    scored: float = 0.0  # answers with a finite reward
    iou: float = 0.0
    format: float = 0.0
    completions: float = 0.0
    zero_spread: float = 0.0  # groups without reward spread
    groups: float = 0.0
    reward_std: float = 0.0  # each group's reward std
    kl: float = 0.0  # k3 over real tokens
    clipped: float = 0.0  # tokens whose gradient the clip removes
    tokens: float = 0.0
    truncated: float = 0.0  # answers cut at max_new_tokens
    loss: float = 0.0

    def add(self, b, o: losses.LossOut) -> None:
        fin = torch.isfinite(b.rewards)
        self.reward += float(b.rewards[fin].sum())
        self.scored += float(fin.sum())
        self.iou += float(b.iou.sum())
        self.format += float(b.fmt.sum())
        self.completions += b.rewards.numel()
        self.zero_spread += float(b.zero_spread.sum())
        self.groups += b.zero_spread.numel()
        std = torch.where(fin, b.rewards, torch.nan).std(-1)  # [B], NaN with < 2 finite rewards
        self.reward_std += float(torch.nan_to_num(std, nan=0.0).sum())
        self.kl += o.kl_sum
        self.clipped += o.clipped_sum
        self.tokens += o.n_tokens
        self.truncated += float(b.finished.logical_not().sum())

    def reduce(self, acc) -> StepSums:
        """The sums over every process."""
        if acc.num_processes == 1:
            return self
        names = [f.name for f in dataclasses.fields(self)]
        t = torch.tensor([getattr(self, n) for n in names], dtype=torch.float64, device=acc.device)
        return StepSums(**dict(zip(names, acc.reduce(t, reduction="sum").tolist(), strict=True)))


def step_metrics(acc, buffer: list, outs: list[losses.LossOut], loss: float, cfg) -> dict[str, Any]:
    """Batch-wide statistics, summed over micro-batches and processes before dividing."""
    s = StepSums(loss=loss)
    for b, o in zip(buffer, outs, strict=True):
        s.add(b, o)
    s = s.reduce(acc)
    n, toks = s.completions, max(s.tokens, 1.0)
    return {
        "reward": s.reward / max(s.scored, 1.0),
        "reward_std": s.reward_std / s.groups,
        "iou": s.iou / n,
        "format": s.format / n,
        "kl": s.kl / toks if cfg.beta > 0 else None,
        "clip_frac": s.clipped / toks,
        "zero_spread": s.zero_spread / s.groups,
        "completion_len": s.tokens / n,
        "truncated": s.truncated / n,
        "loss": s.loss,
    }


def policy_gradient_variance(
    acc, units: tuple[float, int] | None, grad_norm: float
) -> tuple[float | None, int | None]:
    """(the step's policy-gradient variance over its gradient units on every process, their
    count); (None, None) when not measured this step. ``units``: this process's (sum of
    ||g_u||^2, number of units), from ``grpo.accumulate``."""
    if units is None:
        return None, None
    unit_sq, n = units
    world = acc.num_processes
    if world > 1:
        t = torch.tensor([unit_sq, float(n)], dtype=torch.float64, device=acc.device)
        unit_sq, n = acc.reduce(t, reduction="sum").tolist()
        n = int(round(n))
    return losses.gradient_variance(unit_sq, n, grad_norm**2, 1 / world), n


def summary_line(m: dict[str, Any], short: bool = False) -> str:
    kl = "-" if m.get("kl") is None else f"{m['kl']:.4f}"
    if short:  # the progress bar's line
        return f"reward {m['reward']:.3f} iou {m['iou']:.3f} kl {kl}"
    return (
        f"reward {m['reward']:.3f} iou {m['iou']:.3f} fmt {m['format']:.2f} kl {kl} "
        f"clip {m['clip_frac']:.3f} zero {m['zero_spread']:.2f} {m['samples_per_s']:.1f} samples/s"
    )


def progress_bar(console, enabled: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=console,
        disable=not enabled,
        transient=False,
    )
