"""`curate manifest`: stage files and plan.json from the tier rows of score runs.

``build`` (pure) puts each kept row of one split per dataset into the stage its tier unlocks and
gives it its stage-start ``weight``; the schedule itself (ranges, blocks, m(t), mix weights) is
``core.plan``'s. ``write`` replaces only files whose bytes change and writes plan.json last, as
the completion record.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import polars as pl

import data_schemas as ds
from core.config import config_values
from core.plan import (
    ManifestConfig,
    ManifestError,
    Plan,
    Stage,
    block_mix,
    blocks,
    entry_stage,
    file_sha256,
    mix_weights,
    stage_ranges,
    stage_tiers,
)
from core.views import select_runs
from core.workspace import Workspace, now, write_file_atomic, write_parquet_staged


def choose_splits(rows: pl.DataFrame, cfg: ManifestConfig) -> tuple[dict[str, str], list[str]]:
    """Dataset -> the split its manifest rows come from, and notes on what was chosen and why."""
    chosen, notes = {}, []
    splits = rows.group_by("dataset").agg(pl.col("split").unique().sort()).sort("dataset")
    for name, have in splits.iter_rows():
        if cfg.split is not None:
            if cfg.split in have:
                chosen[name] = cfg.split
            else:
                notes.append(f"{name}: no split {cfg.split!r} (has {', '.join(have)}): left out")
        elif "train" in have:
            chosen[name] = "train"
        elif len(have) == 1:
            chosen[name] = have[0]
            notes.append(
                f"{name}: only split {have[0]!r} exists, so its samples are the training data; "
                "evaluate on other data"
            )
        else:
            notes.append(f"{name}: splits {', '.join(have)} and none is 'train': left out (use --split)")
    return chosen, notes


@dataclass
class BuiltPlan:
    stages: dict[int, pl.DataFrame]  # stage -> MANIFEST rows
    plan: Plan


def build(rows: pl.DataFrame, cfg: ManifestConfig, source: dict[str, Any] | None = None) -> BuiltPlan:
    """Stage manifests from tier rows joined with their samples (``MANIFEST`` columns plus kept,
    filter_reason, pool, rank). Pure: no I/O."""
    wanted = set(cfg.datasets) | set(cfg.grounding_datasets)
    notes: list[str] = []
    absent = sorted(set(cfg.datasets) - set(rows["dataset"].unique().to_list()))
    if absent:
        notes.append(f"curriculum datasets without tiered rows: {', '.join(absent)}")
    rows = rows.filter(pl.col("dataset").is_in(sorted(wanted)))
    chosen, split_notes = choose_splits(rows, cfg)
    notes += split_notes
    rows = rows.filter(
        pl.col("split") == pl.col("dataset").replace_strict(chosen, default=None, return_dtype=pl.String)
    )
    filtered = rows.filter(~pl.col("kept"))
    dropped = (
        {}
        if cfg.include_filtered
        else dict(filtered.group_by("filter_reason").len().sort("filter_reason").iter_rows())
    )
    if not cfg.include_filtered:
        rows = rows.filter(pl.col("kept"))
    ground = rows.filter(pl.col("dataset").is_in(list(cfg.grounding_datasets)))
    cur = rows.filter(pl.col("dataset").is_in(list(cfg.datasets)))
    cur = cur.with_columns(entry_stage(cur, cfg).alias("_entry"))
    has_ground = ground.height > 0 and cfg.grounding_steps > 0
    if ground.height == 0 and cfg.grounding_steps > 0:
        notes.append("no grounding rows: stage 0 dropped, its steps go to the curriculum")
    ranges = stage_ranges(cfg, has_ground)
    blks = blocks(cfg, ranges)
    stages: dict[int, pl.DataFrame] = {}
    info: list[Stage] = []
    order = ["dataset", "tier", "s_diff", "sample_id"]
    for stage, a, b in ranges:
        if stage == 0:
            part = ground
        else:
            part = cur.filter(pl.col("tier").is_in(stage_tiers(cfg, stage)))
            if cfg.schedule == "curriculum":
                part = part.filter(pl.col("_entry") <= stage)
        part = part.sort(order)
        blks = [block_mix(part, blk, cfg) if blk.stage == stage else blk for blk in blks]
        first = next(blk for blk in blks if blk.steps[0] == a)
        w = mix_weights(part, first) if part.height else np.zeros(0)
        stages[stage] = part.with_columns(
            pl.lit(stage, pl.Int32).alias("stage"), pl.Series("weight", w, pl.Float64)
        ).select(ds.MANIFEST.names)
        notes += _stage_notes(part, stage, cfg)
        info.append(
            Stage(
                stage=stage,
                name="grounding" if stage == 0 else f"curriculum {stage}",
                file=f"stage{stage}.parquet",
                steps=(a, b),
                rows=part.height,
                tiers=tuple(stage_tiers(cfg, stage)),
                rows_by_dataset=dict(sorted(part.group_by("dataset").len().iter_rows())),
                rows_by_tier=dict(sorted(part.group_by("tier").len().iter_rows())),
            )
        )
    plan = Plan(
        schedule=cfg.schedule,
        params=cfg,
        total_steps=cfg.total_steps,
        recompose_every=cfg.recompose_every,
        curriculum_start=ranges[0][2] if ranges[0][0] == 0 else 0,
        stages=tuple(info),
        blocks=tuple(blks),
        splits=chosen,
        filtered_out=dropped,
        source=source or {},
        notes=tuple(notes),
    )
    return BuiltPlan(stages, plan)


def _stage_notes(part: pl.DataFrame, stage: int, cfg: ManifestConfig) -> list[str]:
    """What the plan says of a stage's rows: empty, or a curriculum stage lacking a kind."""
    if part.height == 0:
        return [f"stage {stage} is empty"]
    if cfg.schedule == "curriculum" and stage > 0:
        held = set(part["tier"].unique().to_list())
        if "easy" not in held:
            return [f"stage {stage} holds no easy rows: its other rows take the share m(t) too"]
        if held == {"easy"}:
            return [f"stage {stage} holds only easy rows: they take the share 1 - m(t) too"]
    return []


# ----------------------------------------------------------------------------------------------
# the workspace side

ROWS_SQL = """
SELECT t.sample_id, s.dataset, s.split, s.task, i.image_root || '/' || i.file_name AS image_path,
       i.width, i.height, s.prompt_text, s.category, s.boxes, t.tier, t.s_diff,
       t.kept, t.filter_reason, t.pool, t.rank
FROM tiers t JOIN samples s USING (sample_id) JOIN images i USING (image_id)
-- each (dataset, split) reads the tiers of the score run the run-selection rule gives it
JOIN score_selection x ON x.run_id = t.run_id AND x.dataset = s.dataset AND x.split = s.split
WHERE t.scorer = $by
"""


def load_rows(con, cfg: ManifestConfig) -> tuple[pl.DataFrame, dict[str, Any]]:
    """The tier rows to build from, and the plan's ``source`` record (the run selection, its score
    runs and their tier runs)."""
    try:
        return _load_rows(con, cfg)
    except duckdb.CatalogException as e:  # a database from before tiers existed
        raise ManifestError(f"no tiers yet ({str(e).splitlines()[0]}): run `curate tier` first") from None


def _records(con, sql: str, params: list) -> list[dict]:
    cur = con.execute(sql, params)
    cols = [d[0] for d in cur.description]
    return [_jsonable(dict(zip(cols, r, strict=True))) for r in cur.fetchall()]


def _load_rows(con, cfg: ManifestConfig) -> tuple[pl.DataFrame, dict[str, Any]]:
    sel = select_runs(con, cfg.run_ids, cfg.model, datasets=(*cfg.grounding_datasets, *cfg.datasets))
    score_runs, tier_runs = [], []
    for run_id in sel.run_ids:
        tr = _records(con, "SELECT * FROM tier_runs WHERE run_id = ? AND scorer = ?", [run_id, cfg.by])
        if not tr:
            raise ManifestError(
                f"score run {run_id} has no tiers by {cfg.by}: run `curate tier --run-id {run_id} --by {cfg.by}` first"
            )
        tier_runs += tr
        score_runs += _records(con, "SELECT * FROM score_runs WHERE run_id = ?", [run_id])
    sel.register(con)
    rows = pl.from_arrow(con.sql(ROWS_SQL, params={"by": cfg.by}).to_arrow_table())
    selection = [asdict(s) for s in sel.slices]
    return rows.sort("sample_id"), {"selection": selection, "score_runs": score_runs, "tier_runs": tier_runs}


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if k == "params" and isinstance(v, str):  # a tier run's resolved config
            v = config_values(v)
        elif k in ("formulas", "flagged_by_reason") and isinstance(v, str):
            v = json.loads(v)
        elif hasattr(v, "isoformat"):
            v = v.isoformat()
        out[k] = v
    return out


@dataclass
class ManifestOutcome:
    out_dir: Path
    plan: Plan
    changed: list[str]  # files written (unchanged files are left alone)


def write(ws: Workspace, built: BuiltPlan) -> ManifestOutcome:
    """Stage files, then plan.json last (the completion record). A file whose bytes would not
    change is not touched; stage files of an older, longer plan are removed."""
    out = ws.root / "manifests"
    out.mkdir(parents=True, exist_ok=True)
    changed, staged, digests = [], [], {}
    try:
        for stage, table in built.stages.items():
            path = out / f"stage{stage}.parquet"
            tmp = write_parquet_staged(table.to_arrow(), path, ds.MANIFEST)
            digests[stage] = file_sha256(tmp)
            if path.exists() and file_sha256(path) == digests[stage]:
                os.unlink(tmp)
            else:
                staged.append((tmp, path))
    except BaseException:
        for tmp, _ in staged:
            os.unlink(tmp)
        raise
    for tmp, path in staged:
        os.replace(tmp, path)
        changed.append(path.name)
    keep = {f"stage{s}.parquet" for s in built.stages}
    for p in out.glob("stage*.parquet"):
        if p.name not in keep:
            p.unlink()
            changed.append(f"-{p.name}")
    plan_path = out / "plan.json"
    stages = tuple(replace(s, sha256=digests.get(s.stage, s.sha256)) for s in built.plan.stages)
    plan = replace(built.plan, stages=stages, created_at=None)
    old = json.loads(plan_path.read_text()) if plan_path.exists() else None
    if old is not None and {k: v for k, v in old.items() if k != "created_at"} == json.loads(plan.to_json()):
        return ManifestOutcome(out, replace(plan, created_at=old.get("created_at")), changed)
    plan = replace(plan, created_at=now().isoformat())
    write_file_atomic(plan_path, plan.to_json())
    changed.append("plan.json")
    return ManifestOutcome(out, plan, changed)


def run_manifest(ws: Workspace, cfg: ManifestConfig) -> ManifestOutcome:
    with ws.connect(read_only=True) as con:
        rows, source = load_rows(con, cfg)
    return write(ws, build(rows, cfg, source))
