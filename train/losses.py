"""GRPO math as small pure functions: group advantages, the clipped objective, the k3 KL, averaging;
and the learning-rate schedule GRPO and SFT share (``lr_at``).

Notation (shapes in comments): B prompts, G completions each, N = B * G rows ordered prompt-major
(row b * G + g), T completion positions (right-padded; ``mask`` marks real tokens, EOS included).

    A_i      = (r_i - mean(r_group)) / (std(r_group) + eps)        group-normalised advantage
    ratio_it = exp(logp_it - old_logp_it)                           importance ratio per token
    pg_it    = -min(ratio_it * A_i, clip(ratio_it, 1 - eps_low, 1 + eps_high) * A_i)
    kl_it    = exp(ref_it - logp_it) - (ref_it - logp_it) - 1       k3 estimator of KL(pi || ref)
    loss     = aggregate(pg_it + beta * kl_it)                      token- or sequence-level

``kl_ratio=True`` weighs the KL term by the (differentiable) ratio, beta * ratio_it * kl_it: the
unbiased reverse-KL gradient of DeepSeek-V3.2, TRL 1.16's default (``use_bias_correction_kl``). It
changes the gradient even on-policy, where the ratio's value is 1. Off by default: the paper's
objective is the original GRPO one.

These are TRL's GRPOTrainer formulas (tests/test_losses.py checks the values and gradients against
TRL 1.16 on identical tensors): ``std`` is the sample standard deviation (Bessel-corrected, TRL's
``nanstd``), ``eps = 1e-4``; sequence-level averaging is TRL's ``loss_type="grpo"`` (each completion's
token mean, then the mean over completions) and token-level is ``"bnpo"`` / ``"dapo"`` (one mean
over every token of the batch, so long answers weigh more).

Loss types (``LOSS_TYPES``, TRL's ``loss_type`` names; ``gspo`` is TRL's ``importance_sampling_level=
"sequence"`` with ``loss_type="grpo"``), each a ratio and an aggregation (``AGGREGATION``):

    grpo     token ratio, clipped; each completion's token mean, then the mean over completions
    bnpo     token ratio, clipped; token mean of each micro-batch (then the mean over micro-batches)
    dapo     token ratio, clipped; token mean over the whole step (every micro-batch and process)
    dr_grpo  token ratio, clipped; token sum / (completions x max_len), max_len a constant
    gspo     w_i = exp(mean_t(logp_it - old_it)) one ratio per completion, clipped; as grpo
    cispo    -sg(min(ratio_it, cap)) * A_i * logp_it: the weight clipped, never the gradient; as dapo

Edge cases, decided once here:
- A NaN reward marks an unscorable answer: it is left out of its group's mean and std and gets
  advantage 0, so it never moves the baseline of its siblings.
- A group whose rewards do not spread (all equal, or fewer than two finite rewards) gets advantage
  0 for every member: it carries no learning signal, and dividing by ``eps`` would amplify noise.
- An empty completion (no real tokens) contributes 0 to every sum; at sequence level it still
  counts as one completion in the mean (as TRL does), at token level it adds no tokens.
- Masked positions are excluded with ``torch.where``, not multiplied by 0, so a NaN or inf in a
  padded position cannot leak into the loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.distributed as dist

from core.rewards import no_spread  # the zero-spread rule, shared with `curate tier`'s no-signal filter

LEVELS = ("sequence", "token")  # the averaging `--loss-level` chooses (grpo and dapo)
LOSS_TYPES = ("grpo", "bnpo", "dapo", "dr_grpo", "gspo", "cispo")
# how each loss type averages its per-token terms: "sequence", "token", or "fixed" (a constant
# denominator, completions x max_len); bnpo is "token" taken per micro-batch (``normaliser``)
AGGREGATION = {
    "grpo": "sequence",
    "gspo": "sequence",
    "bnpo": "token",
    "dapo": "token",
    "cispo": "token",
    "dr_grpo": "fixed",
}
CISPO_CAP = 5.0  # cispo's cap on the weight when epsilon_high is not given (TRL's recommended value)
ADV_EPS = 1e-4  # TRL's epsilon in (r - mean) / (std + eps)


def group_advantages(
    rewards: torch.Tensor, eps: float = ADV_EPS, scale: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages standardised within each group, and which groups have no spread.

    rewards: [B, G] float (NaN = unscorable). Returns (advantages [B, G], zero_spread [B] bool).
    ``scale=False`` only centres (Dr. GRPO's choice: no division by the group std).
    """
    valid = torch.isfinite(rewards)  # [B, G]
    n = valid.sum(-1, keepdim=True)  # [B, 1]
    r = torch.where(valid, rewards, torch.zeros_like(rewards))  # [B, G]
    mean = r.sum(-1, keepdim=True) / n.clamp(min=1)  # [B, 1]
    dev = torch.where(valid, rewards - mean, torch.zeros_like(rewards))  # [B, G]
    std = (dev.pow(2).sum(-1, keepdim=True) / (n - 1).clamp(min=1)).sqrt()  # [B, 1]
    zero = no_spread(std, n)  # [B, 1]: fewer than 2 finite rewards, or std < ZERO_SPREAD
    adv = dev / (std + eps) if scale else dev  # [B, G]
    adv = torch.where(valid & ~zero, adv, torch.zeros_like(adv))
    return adv, zero.squeeze(-1)


def clipped_policy_terms(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    eps_low: float,
    eps_high: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-token clipped surrogate (to minimise), the ratio, and where the clip is active.

    logp, old_logp: [N, T]; advantages: [N]. ``eps_high`` None means symmetric (= eps_low).
    Returns (pg [N, T], ratio [N, T], clipped [N, T] bool). ``clipped`` marks tokens whose gradient
    the clip removes: ratio below 1 - eps_low with A < 0, or above 1 + eps_high with A > 0.
    """
    ratio = torch.exp(logp - old_logp)  # [N, T]
    pg, active = clipped_surrogate(ratio, advantages, eps_low, eps_high)
    return pg, ratio, active


def clipped_surrogate(
    ratio: torch.Tensor, advantages: torch.Tensor, eps_low: float, eps_high: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """-min(ratio * A, clip(ratio, 1 - eps_low, 1 + eps_high) * A) and where the clip is active.

    ratio: [N, T] (one per token) or [N, 1] (one per completion, GSPO); advantages: [N].
    """
    hi = eps_low if eps_high is None else eps_high
    adv = advantages[:, None]  # [N, 1]
    unclipped = ratio * adv
    clipped_obj = torch.clamp(ratio, 1 - eps_low, 1 + hi) * adv
    pg = -torch.minimum(unclipped, clipped_obj)
    active = ((ratio < 1 - eps_low) & (adv < 0)) | ((ratio > 1 + hi) & (adv > 0))
    return pg, active


def sequence_log_ratio(logp: torch.Tensor, old_logp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """GSPO's log importance weight per completion: the mean over its real tokens of logp - old.

    logp, old_logp: [N, T]; mask: [N, T] bool -> [N, 1] (0 for an empty completion).
    """
    d = torch.where(mask, logp - old_logp, torch.zeros_like(logp))  # [N, T]
    return d.sum(-1, keepdim=True) / mask.sum(-1, keepdim=True).clamp(min=1)  # [N, 1]


def k3_kl(logp: torch.Tensor, ref_logp: torch.Tensor) -> torch.Tensor:
    """k3 estimate of KL(policy || reference) per token: exp(d) - d - 1 with d = ref - logp.

    logp, ref_logp: [N, T] -> [N, T], >= 0, and 0 exactly where the two agree.
    """
    d = ref_logp - logp  # [N, T]
    return torch.exp(d) - d - 1


def masked_sum_and_count(
    per_token: torch.Tensor, mask: torch.Tensor, level: str, max_len: int | None = None
) -> tuple[torch.Tensor, int]:
    """The numerator and denominator of a token- or sequence-level mean.

    per_token: [N, T]; mask: [N, T] bool. token: (sum of every real token, number of real tokens);
    sequence: (sum over rows of each row's token mean, N); fixed (Dr. GRPO): (sum of every real
    token, N * max_len). Splitting mean into (sum, count) lets a gradient-accumulation loop divide
    every micro-batch by the count of the whole batch, which makes the accumulated loss exactly the
    batch's mean whatever the micro-batch sizes.
    """
    if level not in (*LEVELS, "fixed"):
        raise ValueError(f"loss level must be one of {', '.join(LEVELS)}, fixed; got {level!r}")
    x = torch.where(mask, per_token, torch.zeros_like(per_token))  # [N, T]
    if level == "token":
        return x.sum(), int(mask.sum())
    if level == "fixed":
        if max_len is None or max_len < 1:
            raise ValueError("a fixed-denominator loss (dr_grpo) needs max_len, the longest answer allowed")
        return x.sum(), int(mask.shape[0]) * int(max_len)
    per_row = x.sum(-1) / mask.sum(-1).clamp(min=1)  # [N]
    return per_row.sum(), int(mask.shape[0])


def masked_mean(per_token: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over real tokens: [N, T], [N, T] -> scalar (0 when there are none)."""
    x = torch.where(mask, per_token, torch.zeros_like(per_token))
    return x.sum() / mask.sum().clamp(min=1)


@dataclass
class LossOut:
    """One micro-batch's loss and its statistics (all detached except ``loss``).

    loss:       scalar, the micro-batch's share: sum / ``normaliser``
    kl_sum, clipped_sum: sums over real tokens; n_tokens: real tokens (for batch-wide means)
    ratio_max:  largest importance ratio over real tokens
    """

    loss: torch.Tensor
    kl_sum: float
    clipped_sum: float
    n_tokens: int
    ratio_max: float

    @classmethod
    def combine(cls, parts: list[LossOut]) -> LossOut:
        """The statistics of the union of ``parts`` (the loss detached when they are several)."""
        if len(parts) == 1:
            return parts[0]
        return cls(
            loss=sum(p.loss.detach() for p in parts),
            kl_sum=sum(p.kl_sum for p in parts),
            clipped_sum=sum(p.clipped_sum for p in parts),
            n_tokens=sum(p.n_tokens for p in parts),
            ratio_max=max(p.ratio_max for p in parts),
        )


def grpo_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    ref_logp: torch.Tensor | None,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    *,
    eps_low: float = 0.2,
    eps_high: float | None = None,
    beta: float = 0.0,
    level: str = "sequence",
    normaliser: float | None = None,
    kl_ratio: bool = False,
    loss_type: str | None = None,
    max_len: int | None = None,
    is_ratio: torch.Tensor | None = None,
) -> LossOut:
    """The GRPO objective on one micro-batch.

    logp: [N, T] current policy (grads flow); old_logp: [N, T] the policy that sampled (equal to
    ``logp`` when each rollout is used once; detached here); ref_logp: [N, T] or None (no KL term,
    needed only when beta > 0; detached here); advantages: [N]; mask: [N, T] bool. ``normaliser``: the denominator of the
    whole batch (``masked_sum_and_count`` summed over micro-batches and processes); None uses this
    micro-batch's own count, i.e. a plain mean. ``kl_ratio``: see the module docstring. The reported
    ``kl_sum`` is always the plain k3 sum. ``loss_type``: one of ``LOSS_TYPES`` (module docstring);
    None keeps ``level``'s choice (sequence: grpo, token: dapo). ``max_len``: dr_grpo's constant
    answer length. For cispo ``eps_high`` is the cap on the weight (``CISPO_CAP`` when None) and
    ``clipped_sum`` counts the tokens whose weight it caps (A > 0); for gspo a clipped completion
    counts all its tokens. ``is_ratio``: [N, T] or [N, 1] sampler-mismatch weights
    (``sampling_correction``) multiplying the policy term, not the KL (TRL's order).
    """
    kind = loss_type or ("grpo" if level == "sequence" else "dapo")
    if kind not in LOSS_TYPES:
        raise ValueError(f"loss type must be one of {', '.join(LOSS_TYPES)}, got {kind!r}")
    if beta and ref_logp is None:
        raise ValueError("beta > 0 needs reference log-probs")
    mask = mask.bool()
    # The sampling policy and the reference are constants of the objective: no gradient flows into
    # them, whatever the caller passes.
    old_logp = old_logp.detach()
    ref_logp = ref_logp.detach() if ref_logp is not None else None
    # Zero the padded positions of the inputs first: a where() on the output alone still sends
    # NaN gradients back through a NaN it discarded.
    logp = torch.where(mask, logp, torch.zeros_like(logp))
    old_logp = torch.where(mask, old_logp, torch.zeros_like(old_logp))
    if ref_logp is not None:
        ref_logp = torch.where(mask, ref_logp, torch.zeros_like(ref_logp))
    if kind == "gspo":
        ratio = torch.exp(sequence_log_ratio(logp, old_logp, mask))  # [N, 1]
    else:
        ratio = torch.exp(logp - old_logp)  # [N, T]
    if kind == "cispo":
        cap = CISPO_CAP if eps_high is None else eps_high
        weight = torch.clamp(ratio, max=cap).detach()  # [N, T]: the gradient is never clipped away
        pg = -weight * advantages[:, None] * logp  # [N, T]
        active = (ratio > cap) & (advantages[:, None] > 0)
    else:
        pg, active = clipped_surrogate(ratio, advantages, eps_low, eps_high)  # [N, T] or [N, 1]
    if is_ratio is not None:
        pg = pg * is_ratio.detach()  # the sampler's draws reweighted towards the trainer's policy
    pg, ratio, active = (x.expand_as(logp) for x in (pg, ratio, active))  # [N, T] x3
    per_token = pg  # [N, T]
    kl = None
    if beta:
        kl = k3_kl(logp, ref_logp)  # [N, T]
        per_token = pg + beta * (kl * ratio if kl_ratio else kl)
    total, count = masked_sum_and_count(per_token, mask, AGGREGATION[kind], max_len)
    denom = float(count) if normaliser is None else float(normaliser)
    loss = total / max(denom, 1.0)
    with torch.no_grad():
        n_tok = int(mask.sum())
        kl_sum = float(torch.where(mask, kl, torch.zeros_like(kl)).sum()) if kl is not None else 0.0
        ratio_max = float(torch.where(mask, ratio, torch.zeros_like(ratio)).max()) if n_tok else 1.0
    return LossOut(
        loss=loss,
        kl_sum=kl_sum,
        clipped_sum=float((active & mask).sum()),
        n_tokens=n_tok,
        ratio_max=ratio_max,
    )


def sampling_correction(
    trainer_logp: torch.Tensor,
    sampler_logp: torch.Tensor,
    mask: torch.Tensor,
    cap: float = 3.0,
    level: str = "token",
) -> tuple[torch.Tensor, float]:
    """Truncated importance weights for answers drawn by another engine (vLLM) than the one that
    scores them: min(exp(trainer - sampler), cap), per token or per answer (the sum of its tokens'
    log-ratios), as TRL's ``vllm_importance_sampling_mode="token_truncate"`` / ``"sequence_truncate"``.

    trainer_logp, sampler_logp: [N, T] (a NaN sampler log-prob counts as no mismatch); mask [N, T].
    Returns (weights [N, T] or [N, 1], the share of real tokens (answers) whose weight the cap cut).
    """
    if level not in ("token", "sequence"):
        raise ValueError(f"sampling correction level must be token or sequence, got {level!r}")
    d = torch.nan_to_num(
        torch.where(mask, trainer_logp - sampler_logp, torch.zeros_like(trainer_logp)), nan=0.0
    )
    if level == "sequence":
        d = d.sum(-1, keepdim=True)  # [N, 1]
    raw = torch.exp(d)
    weights = torch.clamp(raw, max=cap)
    over = raw > cap
    if level == "sequence":
        share = float(over.float().mean()) if over.numel() else 0.0
    else:
        n = int(mask.sum())
        share = float((over & mask).sum()) / n if n else 0.0
    return weights, share


def gradient_variance(
    unit_sq_sum: float, n_units: int, step_sq_norm: float, weight: float = 1.0
) -> float | None:
    """The policy-gradient variance of a step, from the gradients of its n units (micro-batches).

    The step's gradient is G = weight * sum_u g_u (weight 1 / processes under DDP, whose average
    divides by them). Unit u alone estimates it as n * weight * g_u; the variance of that estimate,
    summed over parameters (the trace of its covariance), is

        1 / (n - 1) * sum_u ||n w g_u - G||^2 = ((n w)^2 sum_u ||g_u||^2 - n ||G||^2) / (n - 1)

    ``unit_sq_sum`` = sum_u ||g_u||^2, ``step_sq_norm`` = ||G||^2. None when n < 2 (one unit has no
    spread); never below 0 (rounding).
    """
    if n_units < 2:
        return None
    nw = n_units * weight
    return max((nw * nw * unit_sq_sum - n_units * step_sq_norm) / (n_units - 1), 0.0)


@torch.no_grad()
def gradient_change(params: list[torch.Tensor], before: list[torch.Tensor]) -> torch.Tensor:
    """||grad - before||^2 over every parameter (float64); ``before`` becomes the gradient."""
    sq = torch.zeros((), dtype=torch.float64, device=before[0].device if before else None)
    for p, b in zip(params, before, strict=True):
        if p.grad is None:
            continue  # no gradient yet: nothing added since ``before`` (zeros)
        sq += torch.linalg.vector_norm(p.grad - b, dtype=torch.float64).square()
        b.copy_(p.grad)
    return sq


@torch.no_grad()
def average_gradients(params: list[torch.Tensor], world: int) -> None:
    """What DDP does to the gradients, by hand: their mean over the processes."""
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad)
        p.grad.div_(world)


def lr_at(step: int, total: int, peak: float, warmup_frac: float = 0.1, min_ratio: float = 0.0) -> float:
    """Linear warm-up over ``warmup_frac * total`` steps, then cosine decay to ``min_ratio * peak``
    (the paper's 10% warm-up then cosine). ``step`` counts from 0."""
    warm = max(1, round(warmup_frac * total)) if warmup_frac > 0 else 0
    if step < warm:
        return peak * (step + 1) / warm
    progress = (step - warm) / max(1, total - warm)
    return peak * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def coordinate_values(tokens: torch.Tensor, coord_ids: torch.Tensor, vocab_size: int) -> torch.Tensor:
    """The value of each coordinate token (``coord_ids[v]`` is the token of value ``v``), -1 for
    every other token; same shape as ``tokens``."""
    value_of = torch.full((vocab_size,), -1, dtype=torch.long, device=tokens.device)
    value_of[coord_ids.to(tokens.device)] = torch.arange(len(coord_ids), device=tokens.device)
    return value_of[tokens]


def soft_coordinate_nll(
    logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, coord_ids: torch.Tensor, sigma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Teacher-forced NLL in which a coordinate token's target is a Gaussian over the coordinate
    tokens (``coord_ids[v]`` is the token of value ``v``) centred on its value, ``sigma`` wide.

    With one-hot cross-entropy an answer 2 units off earns the same loss as one 500 off; here the
    neighbours of the true value share its target mass, so a near miss is rewarded and the gradient
    says which way to move (Pix2Seq's binned coordinates, softened as in distribution focal loss).
    Other tokens keep their one-hot target; ``sigma <= 0`` is plain cross-entropy.
    logits [N, T, V], targets and mask [N, T]. Returns (mean loss over the masked tokens, mean
    one-hot NLL of the coordinate tokens alone: the number to compare across sigmas).
    """
    logp = logits.float().log_softmax(-1)
    hard = -logp.gather(-1, targets[..., None]).squeeze(-1)  # [N, T]
    value = coordinate_values(targets, coord_ids, logits.shape[-1])
    is_coord = (value >= 0) & mask
    per_token = hard
    if sigma > 0 and bool(is_coord.any()):
        grid = torch.arange(len(coord_ids), device=logits.device, dtype=torch.float32)
        v = value[is_coord].float()
        q = (-((grid[None, :] - v[:, None]) ** 2) / (2 * sigma**2)).softmax(-1)  # [M, n_coord]
        soft = -(q * logp[is_coord][:, coord_ids]).sum(-1)
        per_token = hard.masked_scatter(is_coord, soft)
    m = mask.to(per_token.dtype)
    loss = (per_token * m).sum() / m.sum().clamp(min=1)
    coord_nll = (hard * is_coord).sum() / is_coord.sum().clamp(min=1)
    return loss, coord_nll.detach()
