"""The SQL surface beyond the tables: the ``difficulty`` view and the README's SQL cookbook.

``difficulty`` is one row per sample: every ``samples`` column, the sample's scores from the most
recently finished score run that scored it, that run's tiers (``tier`` etc. from
``curate tier --by model``, ``heuristic_tier`` from ``--by heuristic``; null until tiered) and
``any_corner_case`` (a target object is flagged a corner case; null when the source does not say).

Joining 1M samples to 1M scores and 2M tier rows takes seconds, too slow for interactive
questions, so ``difficulty`` reads a materialised copy, ``difficulty_cache``. Every writable
``Workspace.connect`` (convert, score, tier) keeps it current: on entry and on a clean exit it
compares a fingerprint of the inputs (row counts and the latest run timestamps of the tables
above, plus ``CACHE_VERSION``) with the one stored in ``difficulty_state`` and rebuilds the copy
when they differ. ``difficulty_live`` is the same query, always current and slower: use it after
editing the tables by hand with another client (or run any ``curate`` writer to refresh).

The cookbook (``COOKBOOK``) is defined once here: the README shows each query with its output on
the sample data (``curate sql --cookbook`` prints that section), the tests run each one on the
sample data, and ``bench/bench_sql.py`` times each one on a 1M-sample workspace.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

CACHE_VERSION = 2  # bump when LIVE_SQL changes: the fingerprint includes it, so caches rebuild

LIVE_SQL = """
WITH latest AS (
    SELECT s.*, r.model
    FROM scores s JOIN score_runs r USING (run_id)
    WHERE r.finished_at IS NOT NULL
    QUALIFY row_number() OVER (PARTITION BY s.sample_id ORDER BY r.finished_at DESC, s.run_id DESC) = 1
), corner AS (
    SELECT u.sample_id, bool_or(o.corner_case) AS any_corner_case
    FROM (SELECT sample_id, unnest(object_ids) AS object_id FROM samples) u
    JOIN objects o USING (object_id)
    GROUP BY u.sample_id
)
SELECT sm.*, c.any_corner_case,
       l.run_id, l.model, l.n_samples, l.iou_mean, l.iou_var, l.iou_max, l.format_rate,
       l.p_sem, l.s_diff,
       t.tier, t.rank AS tier_rank, t.pool AS tier_pool, t.kept, t.filter_reason,
       t.iou_min, t.consensus, t.confidence,
       coalesce(t.h_diff, h.h_diff) AS h_diff, h.tier AS heuristic_tier, h.rank AS heuristic_rank
FROM samples sm
LEFT JOIN corner c USING (sample_id)
LEFT JOIN latest l USING (sample_id)
LEFT JOIN tiers t ON t.run_id = l.run_id AND t.sample_id = sm.sample_id AND t.scorer = 'model'
LEFT JOIN tiers h ON h.run_id = l.run_id AND h.sample_id = sm.sample_id AND h.scorer = 'heuristic'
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
        con.execute("DELETE FROM difficulty_state")
        con.execute("INSERT INTO difficulty_state VALUES (?, now())", [fp])
        con.execute("COMMIT")
    except Exception:
        con.execute("ROLLBACK")
        raise
    return True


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
        "why_filtered",
        "Why were samples filtered out, per dataset?",
        """SELECT dataset, filter_reason, count(*) AS samples,
       round(avg(iou_mean), 3) AS mean_iou, round(avg(iou_var), 4) AS mean_iou_var
FROM difficulty
WHERE NOT kept
GROUP BY ALL
ORDER BY dataset, samples DESC""",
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
    """The README's cookbook section body: each question, its SQL and its output."""
    parts = []
    for i, (r, cols, rows) in enumerate(run_cookbook(con), 1):
        parts.append(f"**{i}. {r.question}**\n\n```sql\n{r.sql}\n```\n\n{markdown_table(cols, rows)}\n")
    return "\n".join(parts)
