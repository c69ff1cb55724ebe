"""The SQL surface beyond the tables: the ``difficulty`` view and the SQL cookbook (docs/data-and-sql.md).

Which score run a sample's row comes from is decided once, here (``SELECTION_SQL``, read by
``select_runs``), for every command (tier, manifest, report, show, sql) and the ``difficulty`` view:
each (dataset, split) takes the latest finished score run of each model that scored it, among the
runs named by ``--run-id`` (default: every finished run, or those of ``--model``). Two models on
the same (dataset, split) are refused (their S_diff are not on one scale, and choosing either by
date would silently swap a dataset's tiers): ``--model`` or ``--run-id`` decides.

``difficulty`` is one row per sample: every ``samples`` column, the sample's scores from the score
run that rule selects for its (dataset, split) (null where two models conflict: see
``difficulty_runs``), that run's tiers (``tier`` etc. from ``curate tier --by model``,
``heuristic_tier`` from ``--by heuristic``; null until tiered) and ``any_corner_case`` (a target
object is flagged a corner case; null when the source does not say). ``difficulty_runs`` holds the
rule's output the cache was built from: one row per (run, dataset, split), ``chosen`` and
``n_models``.

Joining 1M samples to 1M scores and 2M tier rows takes seconds, too slow for interactive
questions, so ``difficulty`` reads a materialised copy, ``difficulty_cache``. Every writable
``Workspace.connect`` (convert, score, tier) keeps it current: on entry and on a clean exit it
compares a fingerprint of the inputs (row counts and the latest run timestamps of the tables
above, plus ``CACHE_VERSION``) with the one stored in ``difficulty_state`` and rebuilds the copy
when they differ. ``difficulty_live`` is the same query, always current and slower: use it after
editing the tables by hand with another client (or run any ``curate`` writer to refresh).

The cookbook (``COOKBOOK``) is defined once here: docs/data-and-sql.md shows each query with its output on
the sample data (``curate sql --cookbook`` prints that section), the tests run each one on the
sample data, and ``bench/bench_sql.py`` times each one on a 1M-sample workspace.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import NamedTuple

import duckdb
import pyarrow as pa

from core.errors import CurateError

CACHE_VERSION = 4  # bump when LIVE_SQL changes: the fingerprint includes it, so caches rebuild

# ----------------------------------------------------------------------------------------------
# which score run each sample's row comes from: one rule, for every command and the view

SELECTION_SQL = """
WITH cover AS (  -- each candidate run's (dataset, split) slices
    SELECT sc.run_id, r.model, r.finished_at, s.dataset, s.split, count(*) AS n_scored
    FROM scores sc JOIN score_runs r USING (run_id) JOIN samples s USING (sample_id)
    WHERE r.finished_at IS NOT NULL AND (len({runs}) = 0 OR list_contains({runs}, sc.run_id))
      AND ({model} IS NULL OR r.model = {model})
    GROUP BY ALL
), ranked AS (  -- the latest run of each (dataset, split, model) takes the slice
    SELECT *, row_number() OVER (
        PARTITION BY dataset, split, model ORDER BY finished_at DESC, run_id DESC) = 1 AS chosen
    FROM cover
)
SELECT run_id, model, dataset, split, n_scored, chosen,
       sum(chosen::INT) OVER (PARTITION BY dataset, split) AS n_models,  -- above 1: refused
       finished_at
FROM ranked
ORDER BY finished_at, run_id, dataset, split
"""
DEFAULT_SELECTION = SELECTION_SQL.format(runs="[]::VARCHAR[]", model="NULL::VARCHAR")


class RunSelectionError(CurateError):
    """No score run to read, an unknown one, or two models on the same samples: one line."""


class NoScoreRunError(RunSelectionError):
    """No finished score run (of the model asked for) scored the samples asked about."""


@dataclass(frozen=True)
class Slice:
    """The score run a (dataset, split) reads, and how many of its samples that run scored."""

    run_id: str
    model: str
    dataset: str
    split: str
    n_scored: int


@dataclass(frozen=True)
class Selection:
    slices: tuple[Slice, ...]

    @property
    def run_ids(self) -> list[str]:
        return list(dict.fromkeys(s.run_id for s in self.slices))

    def line(self) -> str:
        """What every command prints: ``score runs: R (coda/val, base), S (bdd100k/train, base)``."""
        return "score runs: " + describe(self.slices)

    def register(self, con, name: str = "score_selection") -> None:
        """Make the slices a (run_id, dataset, split) relation of ``con`` that queries join."""
        cols = ("run_id", "model", "dataset", "split")
        con.register(
            name, pa.table({c: pa.array([getattr(s, c) for s in self.slices], pa.string()) for c in cols})
        )


def describe(slices: Iterable[Slice]) -> str:
    """``R (bdd100k/train+val, coda/val, base), ...``: each run with its splits and its model."""
    runs: dict[tuple[str, str], dict[str, list[str]]] = {}
    for s in slices:
        runs.setdefault((s.run_id, s.model), {}).setdefault(s.dataset, []).append(s.split)
    parts = [
        f"{r} ({', '.join(f'{d}/' + '+'.join(sp) for d, sp in by_ds.items())}, {m})"
        for (r, m), by_ds in runs.items()
    ]
    return ", ".join(parts) or "none"


class _Cover(NamedTuple):  # a row of SELECTION_SQL
    run_id: str
    model: str
    dataset: str
    split: str
    n_scored: int
    chosen: bool
    n_models: int
    finished_at: object


def select_runs(
    con,
    run_ids: Sequence[str] = (),
    model: str | None = None,
    datasets: Sequence[str] | None = None,
    split: str | None = None,
) -> Selection:
    """The score run of each (dataset, split), by ``SELECTION_SQL``, of ``datasets`` (default: all)
    and ``split`` (default: all); a RunSelectionError says what to pass when it cannot decide."""
    run_ids = list(dict.fromkeys(run_ids))
    try:
        runs = con.execute("SELECT run_id, model FROM score_runs WHERE finished_at IS NOT NULL").fetchall()
        sql = SELECTION_SQL.format(runs="$runs", model="$model")
        rows = [_Cover(*r) for r in con.execute(sql, {"runs": run_ids, "model": model}).fetchall()]
    except duckdb.CatalogException:  # a database from before score runs
        runs, rows = [], []
    known = dict(runs)
    for r in run_ids:
        if r not in known:
            raise RunSelectionError(
                f"--run-id {r}: no finished score run of that id (known: {', '.join(sorted(known)) or 'none'})"
            )
        if model is not None and known[r] != model:
            raise RunSelectionError(f"--run-id {r} is a run of model {known[r]}, not --model {model}")
    where = "/".join(x for x in (", ".join(datasets or ()), split) if x)
    rows = [
        r for r in rows if (datasets is None or r.dataset in datasets) and (split is None or r.split == split)
    ]
    chosen = [r for r in rows if r.chosen]
    if not chosen:
        if not known:
            raise NoScoreRunError("no finished score run in this workspace: run `curate score` first")
        of = f" of model {model}" if model else ""
        raise NoScoreRunError(
            f"no finished score run{of} scored {where or 'any sample'}: run `curate score` first"
            + ("" if model else f" (finished runs: {', '.join(sorted(known))})")
        )
    clash = [r for r in chosen if r.n_models > 1]
    if clash:
        first = clash[0]
        models = ", ".join(
            f"{r.model} (run {r.run_id})"
            for r in clash
            if (r.dataset, r.split) == (first.dataset, first.split)
        )
        raise RunSelectionError(
            f"{first.dataset}/{first.split} is scored by {first.n_models} models, {models}: "
            "choose one with --model M or --run-id R"
        )
    for r in run_ids:
        if not any(c.run_id == r for c in chosen):
            mine = {(x.dataset, x.split) for x in rows if x.run_id == r}
            took = sorted({c.run_id for c in chosen if (c.dataset, c.split) in mine})
            raise RunSelectionError(
                f"--run-id {r}: a later run of its model ({', '.join(took)}) takes every split it scored: leave one out"
                if took
                else f"--run-id {r}: it scored no sample {'of ' + where if where else 'still in the workspace'}"
            )
    return Selection(tuple(Slice(*c[:5]) for c in chosen))


def difficulty_sql(selection: str) -> str:
    """The ``difficulty`` query over the slices ``selection`` gives (a query with run_id, model,
    dataset and split): each sample takes its slice's run."""
    return f"""
WITH sel AS ({selection}), picked AS (
    SELECT sc.*, sel.model
    FROM scores sc JOIN samples s USING (sample_id)
    JOIN sel ON sel.run_id = sc.run_id AND sel.dataset = s.dataset AND sel.split = s.split
), corner AS (
    SELECT u.sample_id, bool_or(o.corner_case) AS any_corner_case
    FROM (SELECT sample_id, unnest(object_ids) AS object_id FROM samples) u
    JOIN objects o USING (object_id)
    GROUP BY u.sample_id
)
SELECT sm.*, c.any_corner_case,
       l.run_id, l.model, l.n_samples, l.iou_mean, l.iou_var, l.iou_max, l.format_rate,
       l.p_sem, l.s_diff, l.label_quality, l.label_issue,
       t.tier, t.rank AS tier_rank, t.pool AS tier_pool, t.kept, t.filter_reason,
       t.iou_min, t.consensus, t.confidence,
       coalesce(t.h_diff, h.h_diff) AS h_diff, h.tier AS heuristic_tier, h.rank AS heuristic_rank
FROM samples sm
LEFT JOIN corner c USING (sample_id)
LEFT JOIN picked l USING (sample_id)
LEFT JOIN tiers t ON t.run_id = l.run_id AND t.sample_id = sm.sample_id AND t.scorer = 'model'
LEFT JOIN tiers h ON h.run_id = l.run_id AND h.sample_id = sm.sample_id AND h.scorer = 'heuristic'
"""


LIVE_SQL = difficulty_sql(f"SELECT * FROM ({DEFAULT_SELECTION}) WHERE chosen AND n_models = 1")

# `train run`'s online difficulty (train/online.py): each (run, sample)'s latest state in the
# history table ``train_difficulty``, which holds every sample of the run from step 0 (the prior)
ONLINE_SQL = """
SELECT run_id, sample_id, dataset, offline_s_diff, online_s_diff, n_updates, last_step, tier,
       offline_tier, status, reason, online_iou_mean, online_iou_var, online_p_sem, rollouts_saved,
       step AS state_step
FROM train_difficulty
QUALIFY row_number() OVER (PARTITION BY run_id, sample_id ORDER BY step DESC) = 1
"""

FINGERPRINT_SQL = f"""
SELECT concat_ws('|', 'v{CACHE_VERSION}',
    (SELECT count(*) FROM samples), (SELECT count(*) FROM objects), (SELECT count(*) FROM scores),
    (SELECT count(*) FROM tiers),
    (SELECT count(*) || '@' || coalesce(max(finished_at)::VARCHAR, '') FROM convert_runs),
    (SELECT count(*) || '@' || coalesce(max(finished_at)::VARCHAR, '') FROM score_runs),
    (SELECT count(finished_at) FROM score_runs),
    (SELECT count(*) || '@' || coalesce(max(created_at)::VARCHAR, '') FROM tier_runs))
"""


def ensure(con) -> None:
    """(Re)create the views and refresh the cache if stale (the tables exist, at their schema)."""
    con.execute(
        "CREATE TABLE IF NOT EXISTS difficulty_state (fingerprint VARCHAR NOT NULL, built_at TIMESTAMPTZ)"
    )
    con.execute(f"CREATE OR REPLACE VIEW difficulty_live AS {LIVE_SQL}")
    con.execute(f"CREATE OR REPLACE VIEW online_difficulty AS {ONLINE_SQL}")
    refresh(con)
    con.execute("CREATE OR REPLACE VIEW difficulty AS SELECT * FROM difficulty_cache")


def refresh(con) -> bool:
    """Rebuild ``difficulty_cache`` if its inputs changed since it was built; True if rebuilt."""
    (fp,) = con.execute(FINGERPRINT_SQL).fetchone()
    old = con.execute("SELECT fingerprint FROM difficulty_state").fetchall()
    has_cache = con.execute(
        "SELECT count(*) FROM duckdb_tables() WHERE table_name = 'difficulty_cache' AND schema_name = 'main'"
    ).fetchone()[0]
    if has_cache and old and old[0][0] == fp:
        return False
    con.execute("BEGIN TRANSACTION")
    try:
        con.execute("CREATE OR REPLACE TABLE difficulty_cache AS SELECT * FROM difficulty_live")
        con.execute(f"CREATE OR REPLACE TABLE difficulty_runs AS {DEFAULT_SELECTION}")
        con.execute("DELETE FROM difficulty_state")
        con.execute("INSERT INTO difficulty_state VALUES (?, now())", [fp])
        con.execute("COMMIT")
    except Exception:
        con.execute("ROLLBACK")
        raise
    return True


def point_difficulty(con, run_ids: Sequence[str] = ()) -> str:
    """For `curate sql`: with ``run_ids``, ``difficulty`` becomes a temporary live view over their
    slices (this connection only). Returns the line saying which runs ``difficulty`` reads."""
    if run_ids:
        sel = select_runs(con, run_ids)
        sel.register(con, "sql_selection")
        con.execute(f"CREATE TEMP VIEW difficulty AS {difficulty_sql('SELECT * FROM sql_selection')}")
        return sel.line()
    try:
        rows = con.execute(
            "SELECT run_id, model, dataset, split, n_scored, n_models FROM difficulty_runs WHERE chosen "
            "ORDER BY finished_at, run_id, dataset, split"
        ).fetchall()
    except duckdb.CatalogException:  # a database the cache was never built in
        return ""
    clash = sorted({f"{r[2]}/{r[3]}" for r in rows if r[5] > 1})
    return (
        "score runs: "
        + describe(Slice(*r[:5]) for r in rows if r[5] == 1)
        + (f"; left out (scored by several models, pass --run-id): {', '.join(clash)}" if clash else "")
    )


@contextmanager
def maintained(con) -> Iterator:
    """Around a writable connection: views and cache current on entry, cache refreshed after a
    body that did not raise (a failed body has rolled back; nothing to refresh)."""
    ensure(con)
    yield con
    refresh(con)


# ----------------------------------------------------------------------------------------------
# the cookbook


@dataclass(frozen=True)
class Recipe:
    name: str
    question: str
    sql: str


COOKBOOK: tuple[Recipe, ...] = (
    Recipe(
        "tier_counts",
        "How many samples per dataset landed in each tier, and how many were filtered out?",
        """SELECT dataset,
       count(*) FILTER (kept AND tier = 'easy')   AS easy,
       count(*) FILTER (kept AND tier = 'medium') AS medium,
       count(*) FILTER (kept AND tier = 'hard')   AS hard,
       count(*) FILTER (NOT kept)                 AS flagged,
       round(avg(s_diff), 3)                      AS mean_s_diff
FROM difficulty
WHERE tier IS NOT NULL
GROUP BY dataset
ORDER BY dataset""",
    ),
    Recipe(
        "hardest_night_pedestrians",
        "Which night-time pedestrians are hardest for the model?",
        """SELECT sample_id, dataset, task, prompt_text, n_targets,
       round(rel_size, 4) AS rel_size, round(iou_mean, 3) AS iou_mean,
       round(iou_var, 3) AS iou_var, round(s_diff, 3) AS s_diff, tier, filter_reason
FROM difficulty
WHERE condition = 'night' AND category = 'pedestrian' AND s_diff IS NOT NULL
ORDER BY s_diff DESC, sample_id
LIMIT 5""",
    ),
    Recipe(
        "label_noise_per_category",
        "Where do we suspect label noise (confident, consistent answers that miss the box)?",
        """SELECT dataset, category,
       count(*)                                         AS scored,
       count(*) FILTER (filter_reason = 'label_noise')  AS label_noise,
       round(100.0 * count(*) FILTER (filter_reason = 'label_noise') / count(*), 1) AS pct,
       round(max(consensus) FILTER (iou_max < 0.3), 3)  AS max_consensus_of_misses
FROM difficulty
WHERE tier IS NOT NULL
GROUP BY ALL
ORDER BY label_noise DESC, scored DESC, dataset, category
LIMIT 8""",
    ),
    Recipe(
        "iou_variance_histogram",
        "How spread out are the G answers? (histogram of the IoU variance)",
        """SELECT round(floor(iou_var / 0.02) * 0.02, 2) AS iou_var_from,
       count(*) AS samples,
       repeat('#', (60 * count(*) / max(count(*)) OVER ())::INT) AS bar
FROM difficulty
WHERE iou_var IS NOT NULL
GROUP BY ALL
ORDER BY iou_var_from""",
    ),
    Recipe(
        "heuristic_vs_model_confusion",
        "Do the heuristic tiers (size, occlusion, wording) agree with the model's tiers?",
        """SELECT tier AS model_tier,
       count(*) FILTER (heuristic_tier = 'easy')   AS heuristic_easy,
       count(*) FILTER (heuristic_tier = 'medium') AS heuristic_medium,
       count(*) FILTER (heuristic_tier = 'hard')   AS heuristic_hard
FROM difficulty
WHERE tier IS NOT NULL AND heuristic_tier IS NOT NULL
GROUP BY tier
ORDER BY list_position(['easy', 'medium', 'hard'], tier)""",
    ),
    Recipe(
        "rank_agreement_per_pool",
        "How well does the heuristic rank samples like the model does (Spearman per tier pool)?",
        """-- Pearson correlation of the two rank columns = Spearman (the tiers' ranks break ties by sample id)
SELECT tier_pool AS pool, count(*) AS samples,
       round(corr(tier_rank, heuristic_rank), 3) AS spearman
FROM difficulty
WHERE tier_rank IS NOT NULL AND heuristic_rank IS NOT NULL
GROUP BY tier_pool
ORDER BY pool""",
    ),
    Recipe(
        "coda_corner_cases_by_tier",
        "Are CODA's corner-case objects harder than its ordinary ones?",
        """SELECT tier, any_corner_case AS corner_case, count(*) AS samples,
       round(avg(s_diff), 3) AS mean_s_diff, round(avg(iou_mean), 3) AS mean_iou
FROM difficulty
WHERE dataset = 'coda' AND tier IS NOT NULL
GROUP BY tier, any_corner_case
ORDER BY list_position(['easy', 'medium', 'hard'], tier), corner_case""",
    ),
    Recipe(
        "difficulty_by_condition",
        "Which driving conditions are hardest?",
        """SELECT condition, count(*) AS samples,
       round(avg(s_diff), 3) AS mean_s_diff, round(avg(iou_mean), 3) AS mean_iou,
       round(100.0 * count(*) FILTER (tier = 'hard') / count(*), 1) AS pct_hard
FROM difficulty
WHERE dataset IN ('coda', 'bdd100k') AND tier IS NOT NULL
GROUP BY condition
ORDER BY mean_s_diff DESC""",
    ),
    Recipe(
        "small_objects",
        "Are small objects harder? (mean S_diff per size bucket: half-decades of box area / image area)",
        """SELECT round(pow(10, floor(2 * log10(rel_size)) / 2), 5) AS rel_size_from,
       count(*) AS samples, round(avg(s_diff), 3) AS mean_s_diff, round(avg(iou_mean), 3) AS mean_iou,
       round(100.0 * count(*) FILTER (tier = 'hard') / count(*), 1) AS pct_hard
FROM difficulty
WHERE s_diff IS NOT NULL AND rel_size > 0
GROUP BY ALL
ORDER BY rel_size_from""",
    ),
    Recipe(
        "train_difficulty_moved",
        "Which samples' difficulty moved most during training run R? (here: the latest run; write its id for R)",
        """SELECT sample_id, dataset, offline_tier, tier, n_updates,
       round(offline_s_diff, 3) AS offline, round(online_s_diff, 3) AS online,
       round(online_s_diff - offline_s_diff, 3) AS moved, status
FROM online_difficulty
WHERE run_id = (SELECT run_id FROM train_runs ORDER BY folded_at DESC, run_id DESC LIMIT 1)
ORDER BY abs(online_s_diff - offline_s_diff) DESC, sample_id
LIMIT 8""",
    ),
    Recipe(
        "why_filtered",
        "Why were samples filtered out, per dataset?",
        """SELECT dataset, filter_reason, count(*) AS samples,
       round(avg(iou_mean), 3) AS mean_iou, round(avg(iou_var), 4) AS mean_iou_var
FROM difficulty
WHERE NOT kept
GROUP BY ALL
ORDER BY dataset, samples DESC""",
    ),
    Recipe(
        "likeliest_label_errors",
        "Which annotations are likeliest wrong, per dataset, and how? (lowest label quality first)",
        """SELECT dataset, sample_id, task, prompt_text, round(label_quality, 3) AS label_quality,
       label_issue, round(iou_mean, 3) AS iou_mean, round(s_diff, 3) AS s_diff, filter_reason
FROM difficulty
WHERE label_quality IS NOT NULL
QUALIFY row_number() OVER (PARTITION BY dataset ORDER BY label_quality, sample_id) <= 2
ORDER BY dataset, label_quality, sample_id""",
    ),
)


def run_cookbook(con, names: list[str] | None = None):
    """``(recipe, columns, rows)`` for each recipe (all by default)."""
    out = []
    for r in COOKBOOK:
        if names and r.name not in names:
            continue
        rel = con.sql(r.sql)
        out.append((r, rel.columns, rel.fetchall()))
    return out


def markdown_table(cols: list[str], rows: list[tuple]) -> str:
    def cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:g}"
        return str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def cookbook_markdown(con) -> str:
    """The cookbook section body of docs/data-and-sql.md: each question, its SQL and its output."""
    parts = []
    for i, (r, cols, rows) in enumerate(run_cookbook(con), 1):
        parts.append(f"**{i}. {r.question}**\n\n```sql\n{r.sql}\n```\n\n{markdown_table(cols, rows)}\n")
    return "\n".join(parts)
