"""Do the cookbook queries (docs/data-and-sql.md) stay interactive on a 1M-sample workspace?

    .venv/bin/python -m bench.bench_sql [--samples 1000000] [--repeats 5] [--quick]

1. Generates (once, cached in bench/data/, git-ignored) a workspace database shaped like a large
   curation: 1M samples over CODA / BDD100K / the RefCOCO family with their heuristic features and
   conditions, their images and target objects (CODA's with corner-case flags), one finished score
   run with 1M ``scores`` rows, and its tiers by model and by heuristic (2M ``tiers`` rows), written
   by the real ``curate.tier.tier`` core from generated filter evidence. Values come from hashes of
   the row number, so the data is the same on every run.
   The ``difficulty`` view reads a materialised cache (see ``core/views.py``); its rebuild time
   is recorded too.
2. Times each query of ``core.views.COOKBOOK`` on a read-only connection (as ``curate sql`` and the
   stock client open it): one warm-up, then the best and the median of N runs of execute + fetch.
3. Writes bench/results/sql.json (sql_quick.json with --quick: 100k samples) and prints a table.
   Target: every query under 200 ms.

Left out: ``rollouts`` (8M rows at G = 8; no cookbook query reads them) and the Parquet files.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "bench" / "data"
RESULTS = REPO / "bench" / "results"
GENERATOR_VERSION = 2  # 2: the difficulty view reads a materialised cache
TARGET_MS = 200.0
RUN_ID = "bench-g8"

# u(k): a uniform number in [0, 1) from the row number i and a salt k
U = "((hash(i, {k}) % 1000003)::DOUBLE / 1000003)"


def u(k: int) -> str:
    return U.format(k=k)


SAMPLES_SQL = f"""
INSERT INTO samples
WITH base AS (
    SELECT i,
           CASE WHEN i % 20 < 5 THEN 'coda' WHEN i % 20 < 14 THEN 'bdd100k'
                WHEN i % 20 < 16 THEN 'refcoco' WHEN i % 20 < 18 THEN 'refcoco+' ELSE 'refcocog' END AS dataset,
           {u(1)} AS u1, {u(2)} AS u2, {u(3)} AS u3, {u(4)} AS u4, {u(5)} AS u5, {u(6)} AS u6
    FROM range($n) t(i)
), more AS (
    SELECT *,
           CASE WHEN dataset = 'coda' THEN 'val' WHEN u1 < 0.8 THEN 'train' ELSE 'val' END AS split,
           ['car', 'pedestrian', 'truck', 'bus', 'traffic sign', 'traffic light', 'bicycle', 'rider',
            'motorcycle', 'dog', 'traffic cone', 'stroller'][1 + (hash(i, 7) % 12)::INT] AS category,
           CASE WHEN dataset LIKE 'refcoco%' THEN 'rec' WHEN u2 < 0.5 THEN 'ground' ELSE 'rec' END AS task,
           1 + (u3 * u3 * 4)::INT AS n_targets,
           CASE WHEN dataset LIKE 'refcoco%' THEN NULL
                ELSE ['sunny', 'clear', 'rainy', 'foggy', 'snowy', 'overcast'][1 + (hash(i, 8) % 6)::INT] END AS weather,
           CASE WHEN dataset LIKE 'refcoco%' THEN NULL
                ELSE ['daytime', 'daytime', 'night', 'dawn/dusk'][1 + (hash(i, 9) % 4)::INT] END AS timeofday
    FROM base
)
SELECT dataset || ':' || lpad(to_hex(hash(i, 0) % 281474976710655), 16, '0') AS sample_id,
       dataset, split,
       dataset || '/' || split || '/' || (i // 10)::VARCHAR AS image_id,
       task,
       CASE WHEN task = 'rec' THEN 'the ' || category || ' on the far left' ELSE category END AS prompt_text,
       category,
       list_transform(range(CASE WHEN task = 'rec' THEN 1 ELSE n_targets END),
                      lambda j: [10.0 + 40 * j, 20.0, 60.0 + 40 * j, 20.0 + 400 * u4]::DOUBLE[4]) AS boxes,
       list_transform(range(CASE WHEN task = 'rec' THEN 1 ELSE n_targets END),
                      lambda j: dataset || ':' || i::VARCHAR || '#' || j::VARCHAR) AS object_ids,
       CASE WHEN dataset LIKE 'refcoco%' THEN 'human' ELSE 'template' END AS expr_source,
       (CASE WHEN task = 'rec' THEN 1 ELSE n_targets END)::INT AS n_targets,
       0.0002 + 0.2 * u4 * u4 AS rel_size,
       0.0001 + 0.1 * u4 * u4 AS min_rel_size,
       CASE WHEN dataset = 'bdd100k' THEN round(u5 * 4) / 4 END AS occlusion,
       CASE WHEN dataset = 'bdd100k' THEN round(u6 * 2) / 4 END AS truncation,
       (CASE WHEN task = 'rec' THEN 6 ELSE 1 END + (u5 * 6)::INT)::INT AS expr_tokens,
       (CASE WHEN task = 'rec' THEN 1 + (u6 * 2)::INT ELSE 0 END)::INT AS expr_spatial,
       ((u2 * 3)::INT)::INT AS expr_attr,
       weather, timeofday,
       CASE WHEN weather = 'foggy' THEN 'fog' WHEN timeofday = 'night' THEN 'night'
            WHEN weather = 'rainy' THEN 'rain' WHEN weather = 'snowy' THEN 'snow'
            WHEN timeofday = 'dawn/dusk' THEN 'dusk' WHEN weather IS NULL THEN 'unknown' ELSE 'day' END AS condition
FROM more
"""

IMAGES_SQL = """
INSERT INTO images
SELECT image_id, any_value(dataset), any_value(split), image_id || '.jpg', '/data/' || any_value(dataset),
       1280, 720, any_value(weather), any_value(timeofday), NULL, image_id
FROM samples GROUP BY image_id
"""

OBJECTS_SQL = """
INSERT INTO objects
SELECT o.object_id, s.image_id, s.dataset, s.split, s.category, s.boxes[o.j + 1], 1000.0, false,
       CASE WHEN s.dataset = 'bdd100k' THEN hash(o.object_id) % 4 = 0 END,
       CASE WHEN s.dataset = 'bdd100k' THEN hash(o.object_id, 1) % 5 = 0 END,
       CASE WHEN s.dataset = 'coda' THEN hash(o.object_id, 2) % 5 < 3 END,
       false, false, o.object_id
FROM samples s, (SELECT sample_id, unnest(object_ids) AS object_id,
                        unnest(range(len(object_ids))) AS j FROM samples) o
WHERE o.sample_id = s.sample_id
"""

SCORES_SQL = f"""
INSERT INTO scores
WITH x AS (
    SELECT sample_id, i,
           least(1.0, greatest(0.0, (1 - rel_size * 2) * {u(11)} + 0.2 * (condition = 'night')::INT * {u(12)})) AS miss,
           {u(13)} AS v, {u(14)} AS sem, {u(15)} AS lq
    FROM (SELECT sample_id, row_number() OVER () AS i, rel_size, condition FROM samples)
)
SELECT '{RUN_ID}', sample_id, 8, 1 - miss, 0.25 * v * (1 - abs(1 - 2 * miss)), least(1.0, 1.2 - miss), 0.7 + 0.3 * sem,
       0.4 + 0.6 * sem,
       (0.5 * miss + 0.25 * least(1.0, v * (1 - abs(1 - 2 * miss))) + 0.25 * (0.6 - 0.6 * sem)),
       sqrt(lq), CASE WHEN lq > 0.9 THEN NULL WHEN lq > 0.3 THEN 'location' WHEN lq > 0.1 THEN 'missing' ELSE 'label' END
FROM x
"""

EVIDENCE_SQL = f"""
SELECT sample_id,
       0.75 + 0.25 * {u(21)} AS parsed_share,
       greatest(0.0, iou_mean - 2 * sqrt(iou_var)) AS iou_min,
       CASE WHEN {u(22)} < 0.02 THEN 0.9 ELSE 0.2 + 0.5 * {u(23)} END AS consensus,
       0.3 + 0.6 * {u(24)} AS confidence,
       8 AS n_answers,
       sqrt(iou_var) AS reward_std
FROM (SELECT *, row_number() OVER () AS i FROM scores)
"""


def build(path: Path, n: int) -> dict:
    """The benchmark database at ``path`` (built once per size and generator version)."""
    import polars as pl
    import pyarrow as pa

    import data_schemas as ds
    from core.workspace import Workspace, now
    from curate.tier import TierConfig, tier

    path.mkdir(parents=True, exist_ok=True)
    ws = Workspace(path)
    info: dict = {}
    t0 = time.perf_counter()
    with ws.connect() as con:
        con.execute(SAMPLES_SQL, {"n": n})
        con.execute(IMAGES_SQL)
        con.execute(OBJECTS_SQL)
        con.execute(SCORES_SQL)
        ts = now()
        run = dict(run_id=RUN_ID, model="bench", model_fingerprint="bench", prompt_version="bench", n_samples=8,
                   temperature=1.0, top_p=1.0, seed=0, started_at=ts, finished_at=ts, n_scored=n,
                   formulas="{}")  # fmt: skip
        con.register("_run", pa.Table.from_pylist([run], schema=ds.SCORE_RUNS))
        con.execute("INSERT INTO score_runs SELECT * FROM _run")
        info["generate_tables_seconds"] = time.perf_counter() - t0
        scores = pl.from_arrow(con.sql("SELECT * FROM scores").to_arrow_table())
        samples = pl.from_arrow(
            con.sql(
                "SELECT sample_id, dataset, rel_size, occlusion, expr_tokens, expr_spatial, expr_attr FROM samples"
            ).to_arrow_table()
        )
        evidence = pl.from_arrow(con.sql(EVIDENCE_SQL).to_arrow_table())
        info["tier_core_seconds"] = {}
        for by in ("model", "heuristic"):
            t1 = time.perf_counter()
            res = tier(scores, samples, evidence, TierConfig(by=by), RUN_ID)
            info["tier_core_seconds"][by] = time.perf_counter() - t1
            con.register("_t", ds.conform(res.table.to_arrow(), ds.TIERS))
            con.execute("INSERT INTO tiers SELECT * FROM _t")
            con.unregister("_t")
        info["counts"] = {
            t: con.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
            for t in ("samples", "images", "objects", "scores", "tiers")
        }
        con.execute("CHECKPOINT")
    info["build_seconds"] = time.perf_counter() - t0
    # what every curate writer pays after changing the inputs at this size: rebuilding the cache
    from core.views import refresh

    with ws.connect() as con:
        con.execute("DELETE FROM difficulty_state")
        t1 = time.perf_counter()
        refresh(con)
        info["cache_refresh_seconds"] = time.perf_counter() - t1
    (path / "built.json").write_text(json.dumps(info, indent=2))
    return info


def time_queries(db: Path, repeats: int) -> dict:
    import duckdb

    from core.views import COOKBOOK

    out = {}
    con = duckdb.connect(str(db), read_only=True)
    try:
        for r in COOKBOOK:
            con.execute(r.sql).fetchall()  # warm-up: first touch of the columns
            runs = []
            for _ in range(repeats):
                t = time.perf_counter()
                rows = con.execute(r.sql).fetchall()
                runs.append((time.perf_counter() - t) * 1000)
            out[r.name] = {
                "best_ms": min(runs),
                "median_ms": statistics.median(runs),
                "runs_ms": runs,
                "rows": len(rows),
                "under_target": statistics.median(runs) < TARGET_MS,
            }
    finally:
        con.close()
    return out


def machine() -> dict:
    import duckdb
    import polars

    return {
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "packages": {"duckdb": duckdb.__version__, "polars": polars.__version__},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=None, help="samples in the generated workspace (1M)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="100k samples, 3 repeats")
    a = p.parse_args(argv)
    n = a.samples or (100_000 if a.quick else 1_000_000)
    repeats = 3 if a.quick else a.repeats
    path = DATA / f"sql_ws_v{GENERATOR_VERSION}_{n}"
    if (path / "built.json").exists():
        built = json.loads((path / "built.json").read_text())
    else:
        import shutil

        shutil.rmtree(path, ignore_errors=True)  # a half-built one from an interrupted run
        print(f"generating a {n:,}-sample workspace in {path} ...", flush=True)
        built = build(path, n)
    queries = time_queries(path / "curate.duckdb", repeats)
    result = {
        "command": ".venv/bin/python -m bench.bench_sql" + (" --quick" if a.quick else ""),
        "generated_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
        "workspace": {"path": str(path.relative_to(REPO)), **built},
        "target_ms": TARGET_MS,
        "repeats": repeats,
        "queries": queries,
        "all_under_target": all(q["under_target"] for q in queries.values()),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / ("sql_quick.json" if a.quick else "sql.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{'query':32s} {'best ms':>9s} {'median ms':>10s} {'rows':>6s}")
    for name, q in queries.items():
        flag = "" if q["under_target"] else f"  over {TARGET_MS:.0f} ms"
        print(f"{name:32s} {q['best_ms']:9.1f} {q['median_ms']:10.1f} {q['rows']:6d}{flag}")
    print(
        f"tier core on {n:,} samples: "
        + ", ".join(f"{k} {v:.2f} s" for k, v in built["tier_core_seconds"].items())
    )
    print(f"difficulty cache rebuild on {n:,} samples: {built['cache_refresh_seconds']:.2f} s")
    print(
        f"results in {out.relative_to(REPO)}; every query under {TARGET_MS:.0f} ms: {result['all_under_target']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
