"""Per-sample difficulty from G scored answers: the paper's S_diff = D(P_sem, V, mean IoU).

Shared by `curate score` (offline, over a score run's rollouts) and `train run` (online, over each
group GRPO trains on: train/online.py), so that both compute S_diff by the same definitions.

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
    miss         = 1 - iou_mean + w_var V             (variance-penalised miss, in [0, 1])
    S_diff       = (w_iou miss + w_sem (1 - P_sem)) / (w_iou + w_sem)

S_diff lies in [0, 1]; higher is harder. Why this D: the paper names its ingredients (higher
variance and lower semantic confidence mean more ambiguity; Fig. 2-1 reads difficulty off the mean
*and* the variance of the IoUs) but not the function. Two orderings must hold:

1. More correct answers never make a sample harder: raising any one answer's IoU lowers S_diff.
2. At equal mean IoU, answers that disagree more (higher V) make it harder.

A sum of separate mean and variance terms breaks 1: for k of G answers at IoU 1 and the rest at 0,
V = k/G (1 - k/G) grows with k up to G/2, and with 4V weighted 0.25 against 0.5 (1 - mean) one
right answer ranked harder than none. In the miss term the variance is a penalty on the mean IoU
(a mean-variance utility): d miss / d iou_j = (-1 + 2 w_var (iou_j - iou_mean)) / G, negative for
every answer because iou_j - iou_mean < 1, so 1 holds for any G when 0 <= w_var <= 1/2; 2 holds
for w_var > 0. The penalty is at most w_var iou_mean (1 - iou_mean) <= 1/8: it orders samples of
similar mean IoU and never outranks the IoU itself. P_sem enters as a separate term so that, at
equal IoUs, less confident or less well-formed answers mean a harder sample (and all-wrong samples
still differ by how sure the model was). Defaults w_iou 0.75, w_var 0.5, w_sem 0.25, recorded in
the score run.

Other difficulty functions to compare against (``DIFFICULTIES``, ``curate score --difficulty``;
the one used and its formula are recorded in ``score_runs.difficulty`` / ``formulas`` and in
``tier_runs``):

    paper        the S_diff above (default)
    pass-rate    1 - mean_k [iou_k >= 0.5]     (the share of answers that miss at Acc@0.5)
    mean-iou     1 - iou_mean                   (the mean alone: no variance, no confidence)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import polars as pl

PASS_IOU = 0.5  # an answer "passes" at IoU >= 0.5 (Acc@0.5, as train eval reports)


@dataclass(frozen=True)
class DifficultyWeights:
    w_iou: float = 0.75  # weight of the miss term
    w_var: float = 0.5  # the IoU variance's coefficient inside the miss term: 0 to 1/2 (see above)
    w_sem: float = 0.25  # weight of 1 - P_sem

    def __post_init__(self):
        if not 0 <= self.w_var <= 0.5:
            raise ValueError(
                f"w_var {self.w_var}: must lie in [0, 0.5] (above, a right answer can make a sample harder)"
            )
        if min(self.w_iou, self.w_sem) < 0 or self.w_iou + self.w_sem <= 0:
            raise ValueError(f"w_iou {self.w_iou}, w_sem {self.w_sem}: must be >= 0 and not both 0")

    def as_dict(self) -> dict:
        return {
            **asdict(self),
            "s_diff": DIFFICULTIES[DEFAULT].formula,
            "p_sem": "mean_k exp(mean_logprob_k)*parsed_ok_k*label_ok_k (missing log-prob: exp = 1)",
            "iou_var": "population variance of the G IoUs (unusable answers count as IoU 0)",
        }


@dataclass(frozen=True)
class Difficulty:
    """One difficulty function: its formula as recorded, and the expression over the per-sample
    statistics (iou_mean, iou_var, p_sem, pass_rate) that computes it."""

    name: str
    formula: str
    expr: Callable[[DifficultyWeights], pl.Expr]


def _paper(w: DifficultyWeights) -> pl.Expr:
    miss = 1 - pl.col("iou_mean") + w.w_var * pl.col("iou_var")
    return (w.w_iou * miss + w.w_sem * (1 - pl.col("p_sem"))) / (w.w_iou + w.w_sem)


DIFFICULTIES: dict[str, Difficulty] = {
    d.name: d
    for d in (
        Difficulty(
            "paper", "(w_iou*(1 - iou_mean + w_var*iou_var) + w_sem*(1 - p_sem)) / (w_iou + w_sem)", _paper
        ),
        Difficulty("pass-rate", f"1 - mean_k [iou_k >= {PASS_IOU}]", lambda w: 1 - pl.col("pass_rate")),
        Difficulty("mean-iou", "1 - iou_mean", lambda w: 1 - pl.col("iou_mean")),
    )
}
DEFAULT = "paper"


def get_difficulty(name: str) -> Difficulty:
    try:
        return DIFFICULTIES[name]
    except KeyError:
        raise ValueError(f"--difficulty {name!r}: choose one of {', '.join(DIFFICULTIES)}") from None


def formulas(name: str, weights: DifficultyWeights) -> dict:
    """What a score run records of how its S_diff was computed (``score_runs.formulas``)."""
    return {**weights.as_dict(), "difficulty": name, "s_diff": get_difficulty(name).formula}


def group_stats(
    iou,
    parsed_ok,
    label_ok,
    mean_logprob,
    weights: DifficultyWeights = DifficultyWeights(),
    difficulty: str = DEFAULT,
) -> dict[str, float]:
    """The statistics of one group of G answers (arrays of length G), by ``s_diff_frame``'s
    definitions: iou_mean, iou_var, iou_max, format_rate, p_sem, s_diff. ``mean_logprob`` NaN or
    None counts as probability 1, as there."""
    frame = pl.DataFrame(
        {
            "sample_id": ["x"] * len(iou),
            "iou": pl.Series(list(iou), dtype=pl.Float64),
            "parsed_ok": pl.Series(list(parsed_ok), dtype=pl.Boolean),
            "label_ok": pl.Series(list(label_ok), dtype=pl.Boolean),
            "mean_logprob": pl.Series(list(mean_logprob), dtype=pl.Float64, strict=False),
        }
    )
    row = s_diff_frame(frame, weights, difficulty).row(0, named=True)
    return {k: float(row[k]) for k in ("iou_mean", "iou_var", "iou_max", "format_rate", "p_sem", "s_diff")}


def s_diff_frame(
    rollouts: pl.DataFrame, weights: DifficultyWeights = DifficultyWeights(), difficulty: str = DEFAULT
) -> pl.DataFrame:
    """One row per sample_id (``SCORES`` columns but run_id) from rollout rows with iou,
    parsed_ok, label_ok and mean_logprob; ``s_diff`` by the named difficulty function (see the
    module docstring for the formulas)."""
    fn = get_difficulty(difficulty)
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
        (iou >= PASS_IOU).cast(pl.Float64).mean().alias("pass_rate"),
    )
    s_diff = fn.expr(weights).clip(0.0, 1.0)  # the clip only removes float error
    return stats.with_columns(s_diff.alias("s_diff")).drop("pass_rate")
