"""The GRPO math: values worked out by hand, the edge cases, and TRL 1.16's loss on identical tensors."""

from __future__ import annotations

import json
import math
import types
from collections import defaultdict

import pytest
import torch

from train.losses import (
    ADV_EPS,
    AGGREGATION,
    clipped_policy_terms,
    gradient_variance,
    group_advantages,
    grpo_loss,
    k3_kl,
    masked_sum_and_count,
    sampling_correction,
    soft_coordinate_nll,
)

E = math.e


# ----------------------------------------------------------------------------------------------
# advantages
def test_advantages_are_standardised_within_each_group():
    adv, zero = group_advantages(torch.tensor([[1.0, 2.0, 3.0], [10.0, 10.0, 13.0]]))
    # group 0: mean 2, sample std 1; group 1: mean 11, sample std sqrt((1 + 1 + 4) / 2) = sqrt(3)
    s3 = math.sqrt(3)
    expected = [
        [-1 / (1 + ADV_EPS), 0.0, 1 / (1 + ADV_EPS)],
        [-1 / (s3 + ADV_EPS), -1 / (s3 + ADV_EPS), 2 / (s3 + ADV_EPS)],
    ]
    assert torch.allclose(adv, torch.tensor(expected), atol=1e-6)
    assert zero.tolist() == [False, False]


def test_all_equal_rewards_give_zero_advantage_and_count_as_zero_spread():
    adv, zero = group_advantages(
        torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 1.0]])
    )
    assert adv[:2].abs().max() == 0
    assert zero.tolist() == [True, True, False]
    # [0, 1, 0, 1]: mean 0.5, sample std sqrt(4 * 0.25 / 3)
    a = 0.5 / (math.sqrt(1 / 3) + ADV_EPS)
    assert torch.allclose(adv[2], torch.tensor([-a, a, -a, a]), atol=1e-6)


def test_nan_rewards_never_poison_the_baseline():
    adv, zero = group_advantages(torch.tensor([[1.0, float("nan"), 3.0], [float("nan"), 1.0, float("nan")]]))
    # group 0 is computed from {1, 3} alone: mean 2, sample std sqrt(2); the NaN answer gets 0
    s2 = math.sqrt(2)
    assert torch.allclose(adv[0], torch.tensor([-1 / (s2 + ADV_EPS), 0.0, 1 / (s2 + ADV_EPS)]), atol=1e-6)
    # group 1 has one finite reward: no spread, no signal
    assert adv[1].tolist() == [0.0, 0.0, 0.0]
    assert zero.tolist() == [False, True]
    assert torch.isfinite(adv).all()
    all_nan, z = group_advantages(torch.full((2, 4), float("nan")))
    assert all_nan.abs().max() == 0 and z.all()
    # inf is as unscorable as NaN
    adv_inf, _ = group_advantages(torch.tensor([[1.0, float("inf"), 3.0]]))
    assert torch.allclose(adv_inf, adv[:1], atol=1e-6)


def test_unscaled_advantages_only_centre():
    adv, _ = group_advantages(torch.tensor([[1.0, 2.0, 6.0]]), scale=False)
    assert adv.tolist() == [[-2.0, -1.0, 3.0]]


# ----------------------------------------------------------------------------------------------
# clipped objective, KL, averaging
def test_clipped_ratio_by_hand():
    # logp - old = 1 -> ratio e; logp - old = -1 -> ratio 1/e; eps 0.2
    logp = torch.tensor([[1.0], [1.0], [-1.0], [-1.0]])
    old = torch.zeros(4, 1)
    adv = torch.tensor([1.0, -1.0, -1.0, 1.0])
    pg, ratio, active = clipped_policy_terms(logp, old, adv, 0.2)
    assert ratio[:, 0].tolist() == pytest.approx([E, E, 1 / E, 1 / E])
    # A > 0, ratio e: capped at 1.2 (clip active); A < 0, ratio e: the unclipped -e is the min
    # (no clip: a bad answer made more likely is always pushed down); A < 0, ratio 1/e: -0.8 wins
    # (clip active); A > 0, ratio 1/e: 1/e wins (no clip)
    assert pg[:, 0].tolist() == pytest.approx([-1.2, E, 0.8, -1 / E])
    assert active[:, 0].tolist() == [True, False, True, False]


def test_higher_upper_clip():
    logp, old, adv = torch.tensor([[1.0]]), torch.zeros(1, 1), torch.tensor([2.0])
    pg, _, active = clipped_policy_terms(logp, old, adv, 0.2, eps_high=0.28)
    assert pg.item() == pytest.approx(-2 * 1.28)
    assert active.item()
    pg, _, active = clipped_policy_terms(torch.tensor([[0.2]]), old, adv, 0.2, eps_high=0.28)
    assert pg.item() == pytest.approx(-2 * math.exp(0.2))  # e^0.2 = 1.2214 < 1.28: inside the clip
    assert not active.item()


def test_k3_kl_by_hand():
    logp = torch.tensor([[0.0, math.log(0.5), -1.0]])
    ref = torch.tensor([[math.log(0.5), math.log(0.5), -3.0]])
    kl = k3_kl(logp, ref)
    # d = ref - logp: -log 2 -> 0.5 + log 2 - 1; 0 -> 0; -2 -> e^-2 + 2 - 1
    assert kl[0].tolist() == pytest.approx([0.5 + math.log(2) - 1, 0.0, math.exp(-2) + 1])
    assert (k3_kl(torch.randn(5, 7), torch.randn(5, 7)) >= 0).all()


def test_token_versus_sequence_averaging_and_empty_completions():
    x = torch.tensor([[1.0, 2.0, 0.0], [3.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    mask = torch.tensor([[1, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)  # row 2: an empty completion
    s, n = masked_sum_and_count(x, mask, "token")
    assert (s.item(), n) == (6.0, 3)  # (1 + 2 + 3) / 3 tokens
    s, n = masked_sum_and_count(x, mask, "sequence")
    assert (s.item(), n) == (4.5, 3)  # (1.5 + 3 + 0) over 3 completions: the empty one counts as 0
    with pytest.raises(ValueError, match="loss level"):
        masked_sum_and_count(x, mask, "batch")


def test_padding_cannot_leak_nan_into_the_loss():
    logp = torch.tensor([[-1.0, float("nan")], [-2.0, float("inf")]], requires_grad=True)
    mask = torch.tensor([[1, 0], [1, 0]], dtype=torch.bool)
    out = grpo_loss(logp, logp.detach(), torch.zeros(2, 2), torch.tensor([1.0, -1.0]), mask, beta=0.1)
    assert torch.isfinite(out.loss)
    out.loss.backward()
    assert torch.isfinite(logp.grad).all()
    assert logp.grad[:, 1].abs().max() == 0


def test_on_policy_loss_and_gradient_by_hand():
    # One rollout used once: ratio 1, so the loss is -mean(A) and d loss / d logp_it = -A_i / (n_i N)
    logp = torch.tensor([[-1.0, -2.0, 0.0], [-0.5, 0.0, 0.0]], requires_grad=True)
    mask = torch.tensor([[1, 1, 0], [1, 0, 0]], dtype=torch.bool)
    adv = torch.tensor([1.5, -0.5])
    out = grpo_loss(logp, logp.detach(), None, adv, mask, level="sequence")
    assert out.loss.item() == pytest.approx(-(1.5 - 0.5) / 2)
    out.loss.backward()
    assert torch.allclose(logp.grad, torch.tensor([[-1.5 / 4, -1.5 / 4, 0.0], [0.5 / 2, 0.0, 0.0]]))
    assert out.clipped_sum == 0 and out.n_tokens == 3
    logp.grad = None
    out = grpo_loss(logp, logp.detach(), None, adv, mask, level="token")
    assert out.loss.item() == pytest.approx(-(1.5 + 1.5 - 0.5) / 3)
    out.loss.backward()
    assert torch.allclose(logp.grad, torch.tensor([[-0.5, -0.5, 0.0], [0.5 / 3, 0.0, 0.0]]))


def test_batch_normaliser_makes_accumulation_exact():
    torch.manual_seed(0)
    logp = torch.randn(6, 5)
    old = logp + 0.1 * torch.randn(6, 5)
    ref = logp + 0.1 * torch.randn(6, 5)
    adv = torch.randn(6)
    mask = torch.rand(6, 5) > 0.3
    mask[0] = False  # an empty completion too
    for level in ("token", "sequence"):
        whole = grpo_loss(logp, old, ref, adv, mask, beta=0.04, level=level).loss
        _, n_all = masked_sum_and_count(torch.zeros(6, 5), mask, level)
        parts = sum(
            grpo_loss(logp[s], old[s], ref[s], adv[s], mask[s], beta=0.04, level=level, normaliser=n_all).loss
            for s in (slice(0, 2), slice(2, 3), slice(3, 6))
        )
        assert parts.item() == pytest.approx(whole.item(), abs=1e-6)
    for kind in ("dr_grpo", "gspo", "cispo"):
        kw = dict(beta=0.04, loss_type=kind, max_len=5, eps_high=1.1 if kind == "cispo" else None)
        whole = grpo_loss(logp, old, ref, adv, mask, **kw).loss
        _, n_all = masked_sum_and_count(torch.zeros(6, 5), mask, AGGREGATION[kind], 5)
        parts = sum(
            grpo_loss(logp[s], old[s], ref[s], adv[s], mask[s], normaliser=n_all, **kw).loss
            for s in (slice(0, 2), slice(2, 3), slice(3, 6))
        )
        assert parts.item() == pytest.approx(whole.item(), abs=1e-6), kind


def test_beta_needs_a_reference():
    with pytest.raises(ValueError, match="reference"):
        grpo_loss(
            torch.zeros(1, 1),
            torch.zeros(1, 1),
            None,
            torch.ones(1),
            torch.ones(1, 1, dtype=torch.bool),
            beta=0.1,
        )


def test_old_and_reference_log_probs_get_no_gradient_whatever_the_caller_passes():
    # a caller that hands over the policy's own log-probs (undetached) as old and reference:
    # the gradient must still be that of the objective with both held constant
    torch.manual_seed(1)
    mask = torch.rand(4, 6) > 0.2
    adv = torch.randn(4)
    base = torch.randn(4, 6)
    grads = []
    for detach in (True, False):
        logp = base.clone().requires_grad_(True)
        old = (logp + 0.05).detach() if detach else logp + 0.05
        ref = (logp - 0.1).detach() if detach else logp - 0.1
        grpo_loss(logp, old, ref, adv, mask, beta=0.1, level="token").loss.backward()
        grads.append(logp.grad)
    assert torch.allclose(grads[0], grads[1], atol=1e-7)
    assert grads[0].abs().sum() > 0


def test_gradient_variance_by_hand():
    # two micro-batches adding g1 = [1, 0] and g2 = [0, 1]: G = [1, 1]; alone each estimates G as
    # 2 g: [2, 0] and [0, 2], off by [1, -1] and [-1, 1]; (2 + 2) / (2 - 1) = 4
    assert gradient_variance(1.0 + 1.0, 2, 2.0) == pytest.approx(4.0)
    # equal contributions: no variance; one unit: none to measure
    assert gradient_variance(2 * 0.25, 2, 1.0) == pytest.approx(0.0)
    assert gradient_variance(1.0, 1, 1.0) is None
    # under DDP (2 processes, 1 micro-batch each, G = (g1 + g2) / 2 with the same g as above
    # doubled): the same units, the same variance
    assert gradient_variance(4.0 + 4.0, 2, 2.0, weight=0.5) == pytest.approx(4.0)
    # three units [1], [2], [6] (weight 1/3 each so that G = 3): estimates 1, 2, 6, variance 7
    assert gradient_variance(1 + 4 + 36, 3, 9.0, weight=1 / 3) == pytest.approx(7.0)


# ----------------------------------------------------------------------------------------------
# against TRL
class _Accel:
    num_processes = 1

    def reduce(self, t, reduction="sum"):
        return t

    def gather(self, t):
        return t

    def gather_for_metrics(self, t):
        return t


def trl_loss(
    logp,
    old,
    ref,
    adv,
    mask,
    *,
    loss_type,
    beta,
    eps_low,
    eps_high,
    kl_ratio=False,
    is_level="token",
    is_ratio=None,
):
    """Run TRL's own ``GRPOTrainer._compute_loss`` on given tensors.

    The trainer method is called on a stand-in ``self`` holding only the attributes it reads; the
    model forward is replaced by a function returning ``logp``, so everything after the forward
    (ratio, clip, KL, aggregation, metrics) is TRL's code.
    """
    from trl import GRPOTrainer  # here, not at the top: it adds seconds to every collection

    t = logp.shape[1]
    stub = types.SimpleNamespace(
        top_entropy_quantile=1.0,
        off_policy_mask_threshold=None,
        importance_sampling_level=is_level,
        beta=beta,
        args=types.SimpleNamespace(use_bias_correction_kl=kl_ratio, delta=None, steps_per_generation=1),
        loss_type=loss_type,
        epsilon_low=eps_low,
        epsilon_high=eps_high,
        use_vllm=is_ratio is not None,
        vllm_importance_sampling_correction=is_ratio is not None,
        model=types.SimpleNamespace(training=True),
        current_gradient_accumulation_steps=1,
        _entropy_bonus_enabled=False,
        aux_loss_enabled=False,
        accelerator=_Accel(),
        _metrics=defaultdict(lambda: defaultdict(list)),
        max_completion_length=t,
    )
    stub._get_per_token_logps_and_entropies = lambda *a, **k: (logp, torch.zeros_like(logp), None)
    n = mask.shape[0]
    inputs = {
        "prompt_ids": torch.zeros(n, 2, dtype=torch.long),
        "prompt_mask": torch.ones(n, 2, dtype=torch.long),
        "completion_ids": torch.zeros(n, t, dtype=torch.long),
        "completion_mask": mask.long(),
        "advantages": adv,
        "old_per_token_logps": old,
        "num_items_in_batch": mask.sum().float(),
    }
    if beta:
        inputs["ref_per_token_logps"] = ref
    if is_ratio is not None:
        inputs["importance_sampling_ratio"] = is_ratio
    loss = GRPOTrainer._compute_loss(stub, None, inputs)
    return loss, stub._metrics["train"]


def _random_batch(seed: int, n: int = 16, t: int = 12):
    g = torch.Generator().manual_seed(seed)
    logp = -torch.rand(n, t, generator=g) * 3
    old = logp + 0.3 * torch.randn(n, t, generator=g)  # off-policy enough that the clip bites
    ref = logp + 0.2 * torch.randn(n, t, generator=g)
    rewards = torch.rand(n // 4, 4, generator=g)
    rewards[0] = 0.7  # a zero-spread group
    adv, _ = group_advantages(rewards)
    lengths = torch.randint(0, t + 1, (n,), generator=g)
    lengths[1] = 0  # an empty completion
    mask = torch.arange(t)[None, :] < lengths[:, None]
    return logp, old, ref, adv.reshape(-1), mask


@pytest.mark.parametrize(
    "level,loss_type,beta,eps_high,kl_ratio",
    [
        ("sequence", "grpo", 0.0, None, False),
        ("sequence", "grpo", 0.04, None, False),
        ("sequence", "grpo", 0.04, 0.28, False),
        ("sequence", "grpo", 0.04, None, True),  # TRL 1.16's default KL weighting
        ("token", "bnpo", 0.04, None, False),
        ("token", "dapo", 0.1, 0.28, True),
    ],
)
def test_loss_value_gradient_and_metrics_match_trl(level, loss_type, beta, eps_high, kl_ratio):
    logp, old, ref, adv, mask = _random_batch(seed=7)
    mine_lp = logp.clone().requires_grad_(True)
    ours = grpo_loss(
        mine_lp,
        old,
        ref,
        adv,
        mask,
        eps_low=0.2,
        eps_high=eps_high,
        beta=beta,
        level=level,
        kl_ratio=kl_ratio,
    )
    ours.loss.backward()
    trl_lp = logp.clone().requires_grad_(True)
    theirs, metrics = trl_loss(
        trl_lp,
        old,
        ref,
        adv,
        mask,
        loss_type=loss_type,
        beta=beta,
        eps_low=0.2,
        eps_high=0.2 if eps_high is None else eps_high,
        kl_ratio=kl_ratio,
    )
    theirs.backward()
    assert ours.loss.item() == pytest.approx(theirs.item(), rel=1e-6, abs=1e-7)
    assert torch.allclose(mine_lp.grad, trl_lp.grad, rtol=1e-5, atol=1e-7)
    assert ours.clipped_sum / ours.n_tokens == pytest.approx(metrics["clip_ratio/region_mean"][0], abs=1e-7)
    assert ours.clipped_sum > 0  # the batch does exercise the clip
    if beta and not kl_ratio:  # TRL logs the ratio-weighted KL when it weighs it
        assert ours.kl_sum / ours.n_tokens == pytest.approx(metrics["kl"][0], rel=1e-6)


# the peers' variants, by their loss_type (TRL's names; gspo = TRL's sequence-level importance
# sampling with loss_type "grpo"): eps_low, eps_high picked so that each one's clip or cap bites
@pytest.mark.parametrize(
    "loss_type,trl_type,is_level,beta,eps_low,eps_high,kl_ratio",
    [
        ("dr_grpo", "dr_grpo", "token", 0.0, 0.2, None, False),
        ("dr_grpo", "dr_grpo", "token", 0.04, 0.2, 0.28, True),
        ("gspo", "grpo", "sequence", 0.0, 0.03, 0.04, False),
        ("gspo", "grpo", "sequence", 0.04, 0.03, 0.04, True),
        ("cispo", "cispo", "token", 0.0, 0.2, 1.2, False),
        ("cispo", "cispo", "token", 0.04, 0.2, 1.2, False),
    ],
)
def test_loss_variants_match_trl(loss_type, trl_type, is_level, beta, eps_low, eps_high, kl_ratio):
    logp, old, ref, adv, mask = _random_batch(seed=11)
    t = logp.shape[1]
    mine_lp = logp.clone().requires_grad_(True)
    ours = grpo_loss(
        mine_lp,
        old,
        ref,
        adv,
        mask,
        eps_low=eps_low,
        eps_high=eps_high,
        beta=beta,
        kl_ratio=kl_ratio,
        loss_type=loss_type,
        max_len=t,  # TRL's max_completion_length in the stand-in
    )
    ours.loss.backward()
    trl_lp = logp.clone().requires_grad_(True)
    theirs, metrics = trl_loss(
        trl_lp,
        old,
        ref,
        adv,
        mask,
        loss_type=trl_type,
        beta=beta,
        eps_low=eps_low,
        eps_high=eps_low if eps_high is None else eps_high,
        kl_ratio=kl_ratio,
        is_level=is_level,
    )
    theirs.backward()
    assert ours.loss.item() == pytest.approx(theirs.item(), rel=1e-6, abs=1e-7)
    assert torch.allclose(mine_lp.grad, trl_lp.grad, rtol=1e-5, atol=1e-7)
    assert ours.clipped_sum > 0  # the batch does exercise the clip (cispo: the cap)
    if loss_type == "cispo":
        assert ours.clipped_sum / ours.n_tokens == pytest.approx(metrics["cispo_clip_ratio"][0], abs=1e-7)
    elif loss_type == "dr_grpo":
        assert ours.clipped_sum / ours.n_tokens == pytest.approx(
            metrics["clip_ratio/region_mean"][0], abs=1e-7
        )
    else:  # gspo: TRL counts clipped completions, we count their tokens (the gradient each removes)
        rows = mask.any(-1)
        assert 0 < metrics["clip_ratio/region_mean"][0] < 1
        assert ours.clipped_sum <= int(mask[rows].sum())


def test_gspo_ratio_is_one_per_completion_by_hand():
    # row 0: log-ratios 0.1 and 0.3 -> one weight e^0.2 for both tokens; row 1 empty: weight 1
    logp = torch.tensor([[0.1, 0.3, 9.0], [0.0, 0.0, 0.0]], requires_grad=True)
    old = torch.zeros(2, 3)
    mask = torch.tensor([[1, 1, 0], [0, 0, 0]], dtype=torch.bool)
    out = grpo_loss(logp, old, None, torch.tensor([1.0, 1.0]), mask, eps_low=0.5, loss_type="gspo")
    w = math.exp(0.2)
    assert out.loss.item() == pytest.approx(-(w + 0) / 2)  # the empty completion counts as 0
    out.loss.backward()
    # d/dlogp_t of -w / 2 with w = exp(mean_t logp_t): -w / (2 * 2) for each real token
    assert logp.grad[0].tolist() == pytest.approx([-w / 4, -w / 4, 0.0])
    assert out.ratio_max == pytest.approx(w)


def test_cispo_caps_the_weight_but_keeps_the_gradient_by_hand():
    # ratio e (above the cap 2) with A = 1: the weight is 2, and the token still gets a gradient
    # -2 * A (PPO's clip would give it none); ratio 1 with A = -1: weight 1, gradient +1
    logp = torch.tensor([[1.0], [0.0]], requires_grad=True)
    old = torch.tensor([[0.0], [0.0]])
    mask = torch.ones(2, 1, dtype=torch.bool)
    out = grpo_loss(logp, old, None, torch.tensor([1.0, -1.0]), mask, eps_high=2.0, loss_type="cispo")
    assert out.loss.item() == pytest.approx(-(2.0 * 1.0 * 1.0 + 1.0 * -1.0 * 0.0) / 2)
    out.loss.backward()
    assert logp.grad[:, 0].tolist() == pytest.approx([-2.0 / 2, 1.0 / 2])
    assert out.clipped_sum == 1


def test_dr_grpo_divides_by_a_constant_length():
    logp = torch.zeros(2, 4, requires_grad=True)
    mask = torch.tensor([[1, 1, 1, 0], [1, 0, 0, 0]], dtype=torch.bool)
    out = grpo_loss(
        logp, logp.detach(), None, torch.tensor([1.0, -1.0]), mask, loss_type="dr_grpo", max_len=8
    )
    assert out.loss.item() == pytest.approx(-(3 * 1.0 + 1 * -1.0) / (2 * 8))
    with pytest.raises(ValueError, match="max_len"):
        grpo_loss(logp, logp.detach(), None, torch.ones(2), mask, loss_type="dr_grpo")
    with pytest.raises(ValueError, match="loss type"):
        grpo_loss(logp, logp.detach(), None, torch.ones(2), mask, loss_type="ppo")


def test_advantages_match_trl_formula_with_nan_rewards():
    from trl.trainer.utils import nanstd  # a pinned dev dependency: a broken install fails here

    rewards = torch.tensor(
        [[0.1, 0.9, float("nan"), 0.4], [0.3, 0.3, 0.3, 0.3], [1.0, float("nan"), 0.0, 0.5]]
    )
    ours, _ = group_advantages(rewards)
    # TRL 1.16 grpo_trainer.py, scale_rewards="group": nanmean / nanstd per group, + 1e-4, NaN -> 0
    mean = torch.nanmean(rewards, dim=1, keepdim=True)
    std = nanstd(rewards, dim=1, keepdim=True)
    theirs = torch.nan_to_num((rewards - mean) / (std + 1e-4), nan=0.0)
    assert torch.allclose(ours, theirs, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# soft coordinate targets (the base model's build)
def _peaked(vocab: int, at: list[int], height: float = 8.0) -> torch.Tensor:
    """[1, T, V] logits, each position peaked at token ``at[t]``."""
    logits = torch.zeros(1, len(at), vocab)
    for t, tok in enumerate(at):
        logits[0, t, tok] = height
    return logits


def test_soft_coordinates_reward_a_near_miss_that_cross_entropy_cannot_tell_from_a_far_one():
    coord_ids = torch.arange(5, 5 + 101)  # tokens 5..105 hold the values 0..100
    targets = torch.tensor([[5 + 50]])  # the value 50
    mask = torch.ones_like(targets, dtype=torch.bool)
    near = _peaked(110, [5 + 52])
    far = _peaked(110, [5 + 95])
    hard_near, c_near = soft_coordinate_nll(near, targets, mask, coord_ids, sigma=0.0)
    hard_far, c_far = soft_coordinate_nll(far, targets, mask, coord_ids, sigma=0.0)
    assert hard_near.item() == pytest.approx(hard_far.item())  # one-hot: both simply wrong
    soft_near, _ = soft_coordinate_nll(near, targets, mask, coord_ids, sigma=3.0)
    soft_far, _ = soft_coordinate_nll(far, targets, mask, coord_ids, sigma=3.0)
    assert soft_near.item() < soft_far.item() - 0.5
    assert c_near.item() == pytest.approx(c_far.item())  # the reported NLL is the one-hot one


def test_soft_coordinates_leave_other_tokens_and_padding_alone():
    coord_ids = torch.arange(5, 5 + 101)
    targets = torch.tensor([[2, 3, 0]])
    mask = torch.tensor([[True, True, False]])
    logits = torch.randn(1, 3, 110)
    soft, coord = soft_coordinate_nll(logits, targets, mask, coord_ids, sigma=10.0)
    lp = logits.log_softmax(-1)
    assert soft.item() == pytest.approx(-(lp[0, 0, 2] + lp[0, 1, 3]).item() / 2, rel=1e-6)
    assert coord.item() == 0.0  # no coordinate token in the answer


def test_soft_coordinate_gradient_points_toward_the_true_value():
    coord_ids = torch.arange(0, 101)
    targets = torch.tensor([[50]])
    mask = torch.ones_like(targets, dtype=torch.bool)
    logits = _peaked(101, [60], height=3.0).requires_grad_(True)
    soft, _ = soft_coordinate_nll(logits, targets, mask, coord_ids, sigma=5.0)
    soft.backward()
    g = -logits.grad[0, 0]  # descent direction
    assert g[52].item() > 0 > g[70].item()  # mass moves from beyond the peak toward 50


# ----------------------------------------------------------------------------------------------
# `train run --loss-type`
def test_loss_type_config_is_checked_in_one_place():
    from train.config import GRPOConfig

    base = dict(model="tiny", manifests=("m.parquet",))
    assert GRPOConfig(**base).objective == "grpo"
    assert GRPOConfig(**base, loss_level="token").objective == "dapo"
    assert GRPOConfig(**base, loss_type="cispo", loss_level="token").objective == "cispo"
    for bad, match in (
        (dict(loss_type="ppo"), "loss_type 'ppo'"),
        (dict(loss_type="dr_grpo"), "give max_new_tokens"),
        (dict(loss_type="gspo", loss_level="token"), "drop loss_level token"),
    ):
        with pytest.raises(ValueError, match=match):
            GRPOConfig(**base, **bad)


@pytest.mark.slow
@pytest.mark.parametrize("loss_type", ["bnpo", "dr_grpo", "gspo", "cispo"])
def test_train_run_trains_with_each_new_loss_type(loss_type, sample_workspace, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    import data_schemas as ds
    from train.cli import app
    from train.data import from_workspace

    rows = from_workspace(sample_workspace, "refcoco", "train")[:12]
    m = tmp_path / "m.parquet"
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST), m)
    args = ["run", "--manifest", str(m), "--model", "tiny", "-w", str(tmp_path), "--run-id", "r"]
    args += ["--max-steps", "1", "--batch-size", "16", "--micro-batch-size", "8", "--group-size", "4"]
    args += ["--max-new-tokens", "32", "--lr", "1e-4", "--grad-var-every", "0", "--no-progress"]
    res = CliRunner().invoke(app, [*args, "--loss-type", loss_type])
    assert res.exit_code == 0, res.output
    run = tmp_path / "runs" / "r"
    assert f'loss_type = "{loss_type}"' in (run / "config.toml").read_text()
    row = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert row["grad_norm"] > 0 and math.isfinite(row["loss"])


# ----------------------------------------------------------------------------------------------
# sampler / trainer mismatch (vLLM rollouts)
def test_truncated_importance_weights_by_hand():
    trainer = torch.tensor([[0.0, -1.0, 5.0], [-2.0, -2.0, 0.0]])
    sampler = torch.tensor([[-2.0, -1.0, 0.0], [-1.0, float("nan"), 0.0]])
    mask = torch.tensor([[1, 1, 0], [1, 1, 0]], dtype=torch.bool)
    w, share = sampling_correction(trainer, sampler, mask, cap=3.0)
    # e^2 = 7.39 capped at 3; e^0 = 1; padding 1; e^-1; a NaN sampler log-prob: no correction
    assert torch.allclose(w, torch.tensor([[3.0, 1.0, 1.0], [math.exp(-1), 1.0, 1.0]]))
    assert share == pytest.approx(1 / 4)
    ws, share_s = sampling_correction(trainer, sampler, mask, cap=3.0, level="sequence")
    assert ws[:, 0].tolist() == pytest.approx([3.0, math.exp(-1)])  # e^(2 + 0) capped; e^(-1 + 0)
    assert share_s == pytest.approx(1 / 2)


@pytest.mark.parametrize(
    "level,loss_type,trl_type", [("token", "grpo", "grpo"), ("sequence", "dapo", "dapo")]
)
def test_sampling_correction_weighs_the_policy_term_as_trl_does(level, loss_type, trl_type):
    logp, old, ref, adv, mask = _random_batch(seed=5)
    sampler = old + 0.4 * torch.randn(old.shape, generator=torch.Generator().manual_seed(1))
    w, share = sampling_correction(old, sampler, mask, cap=2.0, level=level)
    assert 0 < share < 1  # the cap bites
    mine_lp = logp.clone().requires_grad_(True)
    ours = grpo_loss(mine_lp, old, ref, adv, mask, beta=0.04, loss_type=loss_type, is_ratio=w)
    ours.loss.backward()
    trl_lp = logp.clone().requires_grad_(True)
    theirs, _ = trl_loss(
        trl_lp, old, ref, adv, mask, loss_type=trl_type, beta=0.04, eps_low=0.2, eps_high=0.2, is_ratio=w
    )
    theirs.backward()
    assert ours.loss.item() == pytest.approx(theirs.item(), rel=1e-6, abs=1e-7)
    assert torch.allclose(mine_lp.grad, trl_lp.grad, rtol=1e-5, atol=1e-7)
