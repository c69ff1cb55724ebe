"""`curate tier`: difficulty tiers and difficulty-aware filtering over one score run.

Within each pool (a dataset, or every sample with ``--pooled``) samples are ordered by the model's
S_diff (``--by model``) or the heuristic h_diff (``--by heuristic``) and cut at quantiles of the
kept samples (easy 40%, medium, hard 30%). The filters (``label_noise``, ``no_signal_right``,
``no_signal_wrong``) never drop silently: a flagged sample stays in ``tiers`` with ``kept = false``
and its reason. The definitions (h_diff's formula, each filter's rule, why all-wrong samples stay,
what "no signal" means to the trainer) are written once, in docs/curation.md ("curate tier").
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

import data_schemas as ds
from core.config import config_dict, config_toml
from core.errors import CurateError
from core.rewards import match_iou, no_spread, total_reward
from core.views import Selection, select_runs
from core.workspace import Workspace, now, replace_rows

BY = ("model", "heuristic")
H_DIFF_FORMULA = (
    "(w_size*pct(-rel_size) + w_occ*pct(occlusion) + w_expr*pct(expr_tokens + expr_spatial + expr_attr))"
    " / (w_size + w_occ + w_expr), pct = percentile rank within the pool"
)
TIERS = ("easy", "medium", "hard")
REASONS = ("label_noise", "no_signal_right", "no_signal_wrong")
# label_noise fires below this label_quality: chosen by `python -m pipelines.label_threshold` on a
# generated world of its own (bench/results/label_noise.json holds the sweep that chose it)
NOISE_QUALITY = 0.8


class TierError(CurateError):
    """A tiering that cannot run (no score run, bad fractions): one line."""


@dataclass(frozen=True)
class HeuristicWeights:
    size: float = 1.0
    occlusion: float = 1.0
    expression: float = 1.0


@dataclass(frozen=True)
class TierConfig:
    easy: float = 0.4
    hard: float = 0.3
    per_dataset: bool = True
    by: str = "model"
    iou_weight: float = 1.0  # the trainer's reward weights (train run --iou-weight/--format-weight):
    format_weight: float = 1.0  # "no signal" is judged on its alpha * IoU + beta * format
    right_iou: float = 0.5
    wrong_iou: float = 0.5
    noise_quality: float = NOISE_QUALITY  # label_noise: label_quality below this
    noise_agree: float = 0.7  # the older rule, for scores without label_quality
    noise_conf: float = 0.6
    noise_miss: float = 0.3
    noise_min_parsed: float = 0.75
    drop_all_wrong: bool = False  # flag (no_signal_wrong) the samples no answer gets right, without signal
    heuristic: HeuristicWeights = field(default_factory=HeuristicWeights)

    def __post_init__(self):
        if not (0 <= self.easy <= 1 and 0 <= self.hard <= 1 and self.easy + self.hard <= 1):
            raise TierError(f"--easy {self.easy} and --hard {self.hard}: need 0 <= each and easy + hard <= 1")
        if not 0 <= self.noise_quality <= 1:
            raise TierError(f"--noise-quality {self.noise_quality}: a label quality, in [0, 1]")
        if self.by not in BY:
            raise TierError(f"--by {self.by!r}: choose {' or '.join(BY)}")
        w = self.heuristic
        if min(w.size, w.occlusion, w.expression) < 0 or w.size + w.occlusion + w.expression <= 0:
            raise TierError("heuristic weights must be non-negative and not all zero")

    def as_dict(self) -> dict[str, Any]:
        return config_dict(self)


# ----------------------------------------------------------------------------------------------
# the pure core


def answer_evidence(rollouts: pl.DataFrame, alpha: float = 1.0, beta: float = 1.0) -> pl.DataFrame:
    """Per sample, what the filters read from its G answers: n_answers, parsed_share, iou_min,
    reward_std (sample std of the trainer's rewards alpha * IoU + beta * format, a parsed answer
    scoring format 1; 0 with one answer), consensus (mean pairwise IoU of the parsed answers' boxes,
    one-to-one matched as the reward is; null with fewer than 2 parsed) and confidence (mean
    exp(mean_logprob) of the parsed answers; null when no parsed answer has a log-prob)."""
    reward = total_reward(pl.col("iou").fill_nan(0.0), pl.col("parsed_ok").cast(pl.Float64), alpha, beta)
    base = rollouts.group_by("sample_id").agg(
        pl.len().alias("n_answers"),
        reward.std(ddof=1).fill_null(0.0).alias("reward_std"),
        pl.col("parsed_ok").cast(pl.Float64).mean().alias("parsed_share"),
        pl.col("iou").fill_nan(0.0).min().alias("iou_min"),
        pl.col("mean_logprob").filter(pl.col("parsed_ok")).clip(-50.0, 0.0).exp().mean().alias("confidence"),
    )
    parsed = rollouts.filter(pl.col("parsed_ok")).sort("sample_id", "k")
    cons = _consensus(parsed)
    return base.join(cons, on="sample_id", how="left").with_columns(pl.col("confidence").fill_nan(None))


def _consensus(parsed: pl.DataFrame) -> pl.DataFrame:
    """Mean pairwise matched IoU between each sample's parsed answers, vectorised for the common
    case where every answer is a single box; other samples go through ``match_iou`` pair by pair."""
    if parsed.height == 0:
        return pl.DataFrame(schema={"sample_id": pl.String, "consensus": pl.Float64})
    ids = parsed["sample_id"].to_numpy()
    boxes = parsed["boxes"].to_arrow()
    if isinstance(boxes, pa.ChunkedArray):
        boxes = boxes.combine_chunks()
    nbox = np.diff(boxes.offsets.to_numpy())
    flat = boxes.flatten().flatten().to_numpy(zero_copy_only=False).reshape(-1, 4)
    starts = np.r_[0, np.flatnonzero(ids[1:] != ids[:-1]) + 1]
    counts = np.diff(np.r_[starts, len(ids)])
    single = np.add.reduceat(nbox != 1, starts) == 0
    out = np.full(len(starts), np.nan)

    # single-box samples: pad to [S, G, 4] and take every pair at once
    sel = np.flatnonzero(single & (counts >= 2))
    if len(sel):
        g = int(counts[sel].max())
        pos = np.concatenate([np.arange(c) for c in counts[sel]])
        row = np.repeat(np.arange(len(sel)), counts[sel])
        first = np.concatenate([np.arange(s, s + c) for s, c in zip(starts[sel], counts[sel], strict=True)])
        box_at = np.cumsum(np.r_[0, nbox])[first]  # each answer's one box in ``flat``
        pad = np.zeros((len(sel), g, 4))
        mask = np.zeros((len(sel), g), bool)
        pad[row, pos] = flat[box_at]
        mask[row, pos] = True
        lt = np.maximum(pad[:, :, None, :2], pad[:, None, :, :2])  # [S, G, G, 2]
        rb = np.minimum(pad[:, :, None, 2:], pad[:, None, :, 2:])
        inter = np.clip(rb - lt, 0, None).prod(-1)
        area = np.clip(pad[..., 2:] - pad[..., :2], 0, None).prod(-1)  # [S, G]
        union = area[:, :, None] + area[:, None, :] - inter
        with np.errstate(all="ignore"):
            iou = np.where(union > 0, inter / union, 0.0)
        pair = mask[:, :, None] & mask[:, None, :] & ~np.eye(g, dtype=bool)[None]
        out[sel] = (iou * pair).sum((1, 2)) / pair.sum((1, 2))

    # multi-box (or empty-box) samples: exact matching, pair by pair
    ends = np.cumsum(np.r_[0, nbox])
    for i in np.flatnonzero(~single & (counts >= 2)):
        answers = [flat[ends[j] : ends[j + 1]] for j in range(starts[i], starts[i] + counts[i])]
        vals = [
            match_iou(answers[a], answers[b]) if len(answers[a]) and len(answers[b]) else 0.0
            for a in range(len(answers))
            for b in range(a + 1, len(answers))
        ]
        out[i] = float(np.mean(vals))
    return pl.DataFrame({"sample_id": ids[starts], "consensus": out}).with_columns(
        pl.col("consensus").fill_nan(None)
    )


def _pct_rank(expr: pl.Expr, pool: str) -> pl.Expr:
    """Percentile rank in [0, 1] within ``pool`` (average rank for ties); 0.5 for null or a pool
    with a single known value."""
    n = expr.count().over(pool)
    r = (expr.rank("average").over(pool) - 1) / (n - 1)
    return pl.when(n > 1).then(r).otherwise(None).fill_null(0.5)


def heuristic_difficulty(samples: pl.DataFrame, pool: str, w: HeuristicWeights) -> pl.Expr:
    """h_diff (module docstring) as an expression over ``samples`` columns, ranked within ``pool``."""
    complexity = pl.col("expr_tokens") + pl.col("expr_spatial") + pl.col("expr_attr")
    total = w.size + w.occlusion + w.expression
    return (
        w.size * _pct_rank(-pl.col("rel_size"), pool)
        + w.occlusion * _pct_rank(pl.col("occlusion"), pool)
        + w.expression * _pct_rank(complexity.cast(pl.Float64), pool)
    ) / total


def filter_reason(cfg: TierConfig) -> pl.Expr:
    """The first matching filter's name, or null (kept)."""
    flat = no_spread(pl.col("reward_std"), pl.col("n_answers"))
    older = (
        (pl.col("parsed_share") >= cfg.noise_min_parsed)
        & (pl.col("consensus") >= cfg.noise_agree)
        & (pl.col("confidence") >= cfg.noise_conf)
        & (pl.col("iou_max") < cfg.noise_miss)
    )
    quality = pl.col("label_quality")
    noise = pl.when(quality.is_not_null()).then(quality < cfg.noise_quality).otherwise(older).fill_null(False)
    return (
        pl.when(noise)
        .then(pl.lit("label_noise"))
        .when(flat & (pl.col("iou_min") >= cfg.right_iou))
        .then(pl.lit("no_signal_right"))
        .when(flat & (pl.col("iou_max") < cfg.wrong_iou) & pl.lit(cfg.drop_all_wrong))
        .then(pl.lit("no_signal_wrong"))
        .otherwise(pl.lit(None, pl.String))
    )


def assign_tiers(df: pl.DataFrame, difficulty: str, easy: float, hard: float) -> pl.DataFrame:
    """Adds ``rank`` and ``tier`` to a frame with ``pool``, ``sample_id``, ``kept`` and the
    ``difficulty`` column (module docstring: quantiles of the kept rows, flagged rows by value)."""
    df = df.sort("pool", difficulty, "sample_id")
    has_kept = pl.col("kept").any().over("pool")
    base = pl.col("kept") | ~has_kept  # a pool with nothing kept is cut over all its rows
    df = df.with_columns(
        (pl.int_range(pl.len()).over("pool") + 1).cast(pl.Int64).alias("rank"),
        base.alias("_base"),
    ).with_columns(
        pl.col("_base").cast(pl.Int64).cum_sum().over("pool").alias("_brank"),
        pl.col("_base").sum().over("pool").alias("_m"),
    )
    n_easy = (easy * pl.col("_m") + 0.5).floor()
    n_hard = (hard * pl.col("_m") + 0.5).floor()
    cut = df.with_columns(
        pl.when(pl.col("_brank") <= n_easy)
        .then(pl.lit("easy"))
        .when(pl.col("_brank") > pl.col("_m") - n_hard)
        .then(pl.lit("hard"))
        .otherwise(pl.lit("medium"))
        .alias("_cut")
    )
    bounds = (
        cut.filter(pl.col("_base"))
        .group_by("pool")
        .agg(
            pl.col(difficulty).filter(pl.col("_cut") == "easy").max().alias("_easy_max"),
            pl.col(difficulty).filter(pl.col("_cut") == "hard").min().alias("_hard_min"),
        )
    )
    d = pl.col(difficulty)
    by_value = (
        pl.when(d <= pl.col("_easy_max"))
        .then(pl.lit("easy"))
        .when(d >= pl.col("_hard_min"))
        .then(pl.lit("hard"))
        .otherwise(pl.lit("medium"))
    )
    return (
        cut.join(bounds, on="pool", how="left")
        .with_columns(pl.when(pl.col("_base")).then(pl.col("_cut")).otherwise(by_value).alias("tier"))
        .drop("_base", "_brank", "_m", "_cut", "_easy_max", "_hard_min")
    )


def spearman(a: pl.Series | np.ndarray, b: pl.Series | np.ndarray) -> float | None:
    """Rank correlation (average ranks for ties); None when undefined (fewer than 3 rows or a
    constant column)."""
    df = pl.DataFrame({"a": a, "b": b}).drop_nulls()
    if df.height < 3 or df["a"].n_unique() < 2 or df["b"].n_unique() < 2:
        return None
    return float(df.select(pl.corr("a", "b", method="spearman")).item())


@dataclass
class TierResult:
    table: pl.DataFrame  # TIERS columns
    summary: dict[str, Any]


def tier(
    scores: pl.DataFrame, samples: pl.DataFrame, evidence: pl.DataFrame, cfg: TierConfig, run_id: str
) -> TierResult:
    """Tiers for one score run.

    ``scores``: SCORES rows of the run; ``samples``: at least sample_id, dataset and the heuristic
    feature columns; ``evidence``: ``answer_evidence`` of the run's rollouts. Scored samples
    missing from ``samples`` (deleted since scoring) are left out and counted in the summary.
    """
    feats = ["sample_id", "dataset", "rel_size", "occlusion", "expr_tokens", "expr_spatial", "expr_attr"]
    if "label_quality" not in scores.columns:  # scores of a run folded before label quality was kept
        scores = scores.with_columns(pl.lit(None, pl.Float64).alias("label_quality"))
    df = (
        scores.select("sample_id", "iou_mean", "iou_var", "iou_max", "s_diff", "label_quality")
        .join(samples.select(feats), on="sample_id", how="inner")
        .join(
            evidence.select(
                "sample_id", "n_answers", "parsed_share", "iou_min", "reward_std", "consensus", "confidence"
            ),
            on="sample_id",
            how="left",
        )
        .with_columns(
            pl.col("iou_min").fill_null(pl.col("iou_mean")),
            pl.col("parsed_share").fill_null(0.0),
            pl.col("n_answers").fill_null(0),
            pl.col("reward_std").fill_null(0.0),
            (pl.col("dataset") if cfg.per_dataset else pl.lit("all")).alias("pool"),
        )
    )
    df = df.with_columns(heuristic_difficulty(df, "pool", cfg.heuristic).alias("h_diff"))
    df = df.with_columns(filter_reason(cfg).alias("filter_reason")).with_columns(
        pl.col("filter_reason").is_null().alias("kept")
    )
    df = assign_tiers(df, "s_diff" if cfg.by == "model" else "h_diff", cfg.easy, cfg.hard)
    table = df.with_columns(pl.lit(run_id).alias("run_id"), pl.lit(cfg.by).alias("scorer")).select(
        ds.TIERS.names
    )
    return TierResult(table.sort("dataset", "rank"), _summary(df, scores.height, cfg))


def _summary(df: pl.DataFrame, n_scored: int, cfg: TierConfig) -> dict[str, Any]:
    counts = df.group_by("dataset", "tier", "kept").len().sort("dataset", "tier", "kept").to_dicts()
    per_ds: dict[str, dict[str, int]] = {}
    for r in counts:
        key = r["tier"] if r["kept"] else "flagged"
        d = per_ds.setdefault(r["dataset"], {"easy": 0, "medium": 0, "hard": 0, "flagged": 0})
        d[key] += r["len"]
    reasons = df.filter(~pl.col("kept")).group_by("filter_reason").len()
    all_wrong = no_spread(pl.col("reward_std"), pl.col("n_answers")) & (pl.col("iou_max") < cfg.wrong_iou)
    kept_wrong = df.filter(all_wrong & pl.col("kept")).group_by("tier").len()
    rho_ds = {}
    for (name,), g in df.group_by("dataset", maintain_order=True):
        rho_ds[name] = spearman(g["s_diff"], g["h_diff"])
    return {
        "by": cfg.by,
        "n_in": df.height,
        "n_missing_samples": n_scored - df.height,
        "n_kept": int(df["kept"].sum()),
        "n_flagged": int((~df["kept"]).sum()),
        "flagged_by_reason": {r: n for r, n in sorted(reasons.iter_rows())},
        "all_wrong_kept_by_tier": {t: n for t, n in sorted(kept_wrong.iter_rows())},
        "per_dataset": dict(sorted(per_ds.items())),
        "spearman": spearman(df["s_diff"], df["h_diff"]),
        "spearman_per_dataset": dict(sorted(rho_ds.items())),
    }


def digest(table: pl.DataFrame, cfg: TierConfig, run_id: str) -> str:
    """Hash of the result and its parameters: equal digests mean a rerun would change nothing."""
    h = hashlib.sha256(json.dumps([run_id, cfg.as_dict()], sort_keys=True).encode())
    h.update(table.sort("sample_id").hash_rows(seed=0).to_numpy().tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# the workspace side


@dataclass
class TierOutcome:
    run_id: str
    changed: bool
    summary: dict[str, Any]


def run_tiers(
    ws: Workspace, cfg: TierConfig, run_ids: Sequence[str] = (), model: str | None = None
) -> tuple[Selection, list[TierOutcome]]:
    """Tier every score run the run-selection rule picks (``core.views.select_runs``), each run
    whole; returns the selection and one outcome per run."""
    # one writable connection for read and write: it also brings an older database's tables up to date
    with ws.connect() as con:
        sel = select_runs(con, run_ids, model)
        return sel, [_tier_run(con, cfg, r) for r in sel.run_ids]


def run_tier(ws: Workspace, cfg: TierConfig, run_id: str | None = None) -> TierOutcome:
    """Tier the finished score run ``run_id`` (every sample it scored); None: the one run the
    default selection picks (a TierError when it picks several: use ``run_tiers``)."""
    sel, outs = run_tiers(ws, cfg, () if run_id is None else (run_id,))
    if len(outs) != 1:
        raise TierError(f"the default selection holds {len(outs)} score runs ({sel.line()}): name one")
    return outs[0]


def _tier_run(con, cfg: TierConfig, run_id: str) -> TierOutcome:
    """Read one score run, tier it, replace its ``(run_id, scorer)`` rows in ``tiers`` / ``tier_runs``."""
    p = {"run": run_id}
    scores = pl.from_arrow(con.sql("SELECT * FROM scores WHERE run_id = $run", params=p).to_arrow_table())
    if scores.height == 0:
        raise TierError(f"score run {run_id} has no scored samples")
    samples = pl.from_arrow(
        con.sql(
            "SELECT * EXCLUDE (boxes, object_ids) FROM samples WHERE sample_id IN "
            "(SELECT sample_id FROM scores WHERE run_id = $run)",
            params=p,
        ).to_arrow_table()
    )
    rollouts = pl.from_arrow(
        con.sql(
            "SELECT sample_id, k, parsed_ok, boxes, iou, mean_logprob FROM rollouts WHERE run_id = $run",
            params=p,
        ).to_arrow_table()
    )
    old = con.execute(
        "SELECT digest FROM tier_runs WHERE run_id = ? AND scorer = ?", [run_id, cfg.by]
    ).fetchall()
    ((difficulty, formulas),) = con.execute(
        "SELECT difficulty, formulas FROM score_runs WHERE run_id = ?", [run_id]
    ).fetchall()
    s_diff_formula = json.loads(formulas).get("s_diff") if formulas else None
    evidence = answer_evidence(rollouts, cfg.iou_weight, cfg.format_weight)
    result = tier(scores, samples, evidence, cfg, run_id)
    dig = digest(result.table, cfg, run_id)
    if old and old[0][0] == dig:
        return TierOutcome(run_id, False, result.summary)
    s = result.summary
    run_row = dict(
        run_id=run_id,
        scorer=cfg.by,
        created_at=now(),
        easy=cfg.easy,
        hard=cfg.hard,
        per_dataset=cfg.per_dataset,
        n_in=s["n_in"],
        n_kept=s["n_kept"],
        n_flagged=s["n_flagged"],
        flagged_by_reason=json.dumps(s["flagged_by_reason"], sort_keys=True),
        spearman=s["spearman"],
        params=config_toml(cfg),  # the resolved config, as every run keeps it (core/config.py)
        digest=dig,
        difficulty=difficulty,
        formula=s_diff_formula if cfg.by == "model" else H_DIFF_FORMULA,
    )
    tables = {
        "tiers": ds.conform(result.table.to_arrow(), ds.TIERS),
        "tier_runs": pa.Table.from_pylist([run_row], schema=ds.TIER_RUNS),
    }
    replace_rows(con, {"run_id": run_id, "scorer": cfg.by}, tables)
    return TierOutcome(run_id, True, result.summary)
