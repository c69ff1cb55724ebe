"""Per-sample difficulty from G scored answers: the paper's S_diff = D(P_sem, V, mean IoU).

For one sample with G answers k = 1..G:

    iou_k        matched IoU of answer k against the annotation (0 for an unusable answer)
    ok_k         1 if the answer parsed into valid boxes, else 0
    agree_k      1 if the answer's label agrees with the sample's category (an answer without a
                 label counts as agreeing: REC answers are often bare boxes), else 0
    p_k          exp(mean token log-prob of answer k): the model's own per-token answer probability

    iou_mean     = mean_k iou_k
    iou_var  V   = mean_k (iou_k - iou_mean)^2        (population variance, in [0, 0.25])
    iou_max      = max_k iou_k
    format_rate  = mean_k ok_k
    P_sem        = mean_k p_k ok_k agree_k            (the model's own probability of its well-formed,
                   label-consistent answers: high only when the answers are valid *and* confident;
                   the plain share of such answers when no log-probs are available, p_k = 1)
    S_diff       = (w_iou (1 - iou_mean) + w_var min(1, 4 V) + w_sem (1 - P_sem)) / (w_iou + w_var + w_sem)

S_diff lies in [0, 1]; higher is harder. Low mean IoU, high disagreement between the G answers and
low semantic plausibility each make a sample harder; the weights (default 0.5 / 0.25 / 0.25) are
configurable and recorded in the score run.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import polars as pl


@dataclass(frozen=True)
class DifficultyWeights:
    w_iou: float = 0.5
    w_var: float = 0.25
    w_sem: float = 0.25

    def as_dict(self) -> dict:
        return {
            **asdict(self),
            "s_diff": "(w_iou*(1-iou_mean) + w_var*min(1, 4*iou_var) + w_sem*(1-p_sem)) / (w_iou+w_var+w_sem)",
            "p_sem": "mean_k exp(mean_logprob_k)*parsed_ok_k*label_ok_k (missing log-prob: exp = 1)",
            "iou_var": "population variance of the G IoUs (unusable answers count as IoU 0)",
        }


def summarize_frame(rollouts: pl.DataFrame, weights: DifficultyWeights = DifficultyWeights()) -> pl.DataFrame:
    """One row per sample_id (``SCORES`` columns but run_id) from rollout rows with iou,
    parsed_ok, label_ok and mean_logprob (see the module docstring for the formulas)."""
    w = weights
    p = pl.col("mean_logprob").clip(-50.0, 0.0).exp().fill_null(1.0).fill_nan(1.0)
    iou = pl.col("iou").fill_nan(0.0).clip(0.0, 1.0)
    good = (pl.col("parsed_ok") & pl.col("label_ok")).cast(pl.Float64)
    stats = rollouts.group_by("sample_id", maintain_order=True).agg(
        pl.len().cast(pl.Int32).alias("n_samples"),
        iou.mean().alias("iou_mean"),
        iou.var(ddof=0).alias("iou_var"),
        iou.max().alias("iou_max"),
        pl.col("parsed_ok").cast(pl.Float64).mean().alias("format_rate"),
        (p * good).mean().alias("p_sem"),
    )
    s_diff = (
        w.w_iou * (1 - pl.col("iou_mean"))
        + w.w_var * (4 * pl.col("iou_var")).clip(upper_bound=1.0)
        + w.w_sem * (1 - pl.col("p_sem"))
    ) / (w.w_iou + w.w_var + w.w_sem)
    return stats.with_columns(s_diff.alias("s_diff"))
