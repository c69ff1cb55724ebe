"""Per-sample difficulty from G scored answers: the paper's S_diff = D(P_sem, V, mean IoU), and the
variants it is compared against (``DIFFICULTIES``: paper, pass-rate, mean-iou).

Shared by `curate score` (offline, over a score run's rollouts) and `train run` (online, over each
group GRPO trains on: train/online.py), so that both compute S_diff by the same definitions. The
definitions, the defaults (w_iou 0.75, w_var 0.5, w_sem 0.25) and why this D keeps its two
orderings are written once, in docs/curation.md ("Difficulty from the G answers");
tests/test_score.py holds the orderings as property tests.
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
