"""`curate manifest`: stage manifests for the trainer, plus the plan that ties them to their data.

    workspace/manifests/stage0.parquet   the grounding stage (RefCOCO family), when present
    workspace/manifests/stage1.parquet   ... stageN.parquet (``--stages``, default 3)
    workspace/manifests/plan.json        every parameter, the step range of each stage, the mix of
                                         every recomposition block, the source score and tier runs,
                                         the sha256 of every stage file

Schedules (the paper's curriculum and its ablations; every one writes the same files):

    curriculum  the easy rows' share of the draws is m(t) = m0 (1 - t / (wT)) for t <= wT, then
                0, block by block from the first curriculum step; the other 1 - m(t) goes to the
                harder rows the stages have unlocked: the medium tier, cut by rank into N - 1
                slices that enter at stages 1 .. N - 1 (so medium is there from the start, at share
                1 - m(t), which is 0 at the first step), then hard at stage N.
    full        every tier from step 0, no difficulty weighting
    random      every tier from step 0, uniform over rows: no difficulty and no dataset mix
    easy-only   only the easy tier in every stage
    hard-only   only the hard tier in every stage

Steps. ``total_steps`` T_all (5,000) holds the grounding stage (``grounding_steps``, 500; stage 0
is dropped and its steps given to the curriculum when no grounding rows exist) followed by the
N curriculum stages, which split the remaining T = T_all - grounding_steps evenly. The mix is
recomposed every ``recompose_every`` K steps (and at each stage start): each such block fixes
the dataset shares and the easy share for its steps. t in m(t) is the curriculum clock
(step - grounding_steps) and T the paper's total iterations, ``total_steps`` (T_all, grounding
included); m is evaluated at each block's first step, so the easy share changes by at most
m0 K / (wT) from one block to the next.

Dataset mix. In curriculum blocks the primary dataset (CODA) gets a share moving linearly from
``primary_share[0]`` (60%) in the first block to ``primary_share[1]`` (80%) in the last; the other
curriculum datasets (BDD100K) share the rest in proportion to their rows. A dataset missing from a
stage gives its share to the others. Within a dataset, the easy rows share m(t) of its draws and
the stage's other rows 1 - m(t), each uniformly (``mix_weights``). In the grounding stage rows are
uniform.

Rows. Only kept rows (``--include-filtered`` adds the flagged ones), of one split per dataset:
``train`` where the dataset has it, else its only split (the sample data's CODA has only ``val``;
the plan notes it), else the dataset is left out with a note; ``--split`` forces one. A row's
``stage`` is the stage of its file and ``weight`` its sampling probability at the stage's first step
(the file's weights sum to 1); ``weights_at(rows, plan, step)`` gives the recomposed weights at
any step.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

import data_schemas as ds
from curate.errors import CurateError
from curate.tier import TierError, resolve_run
from curate.workspace import Workspace, now, write_file_atomic, write_parquet_staged

SCHEDULES = ("curriculum", "full", "random", "easy-only", "hard-only")
GROUNDING = ("refcoco", "refcoco+", "refcocog")
PLAN_VERSION = 2  # 2: blocks carry easy_share (the easy rows' share of draws), not tier_weight


class ManifestError(CurateError):
    """A manifest that cannot be built (no tiers, bad parameters): one line."""


@dataclass(frozen=True)
class ManifestConfig:
    schedule: str = "curriculum"
    stages: int = 3
    run_ids: tuple[str, ...] = ()  # score runs whose tiers to use (default: the latest finished one)
    by: str = "model"
    total_steps: int = 5000
    recompose_every: int = 500
    grounding_steps: int = 500
    grounding_datasets: tuple[str, ...] = GROUNDING
    datasets: tuple[str, ...] = ("coda", "bdd100k")
    primary: str = "coda"
    primary_share: tuple[float, float] = (0.6, 0.8)
    m0: float = 1.0  # the easy rows' share of the draws at the first curriculum step
    warmup: float = 0.5  # w: easy rows get no draws after w * T curriculum steps (T = total_steps)
    split: str | None = None
    include_filtered: bool = False

    def __post_init__(self):
        problems = []
        if self.schedule not in SCHEDULES:
            problems.append(f"--schedule {self.schedule!r}: choose {', '.join(SCHEDULES)}")
        if self.stages < 1:
            problems.append(f"--stages {self.stages}: need at least 1")
        if self.recompose_every < 1:
            problems.append(f"--recompose-every {self.recompose_every}: need at least 1")
        if not 0 <= self.grounding_steps < self.total_steps:
            problems.append(f"--grounding-steps {self.grounding_steps}: need 0 <= it < --total-steps")
        if self.total_steps - self.grounding_steps < self.stages:
            problems.append("fewer curriculum steps than stages")
        if not all(0 <= s <= 1 for s in self.primary_share):
            problems.append(f"--primary-share {self.primary_share}: shares lie in [0, 1]")
        if not 0 < self.warmup <= 1:
            problems.append(f"--warmup {self.warmup}: w lies in (0, 1]")
        if not 0 <= self.m0 <= 1:
            problems.append(f"--m0 {self.m0}: the easy rows' share of the draws lies in [0, 1]")
        if set(self.datasets) & set(self.grounding_datasets):
            problems.append("a dataset cannot be both a grounding and a curriculum dataset")
        if problems:
            raise ManifestError("; ".join(problems))

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# ----------------------------------------------------------------------------------------------
# the schedule: pure functions of the config


def easy_weight(t: float, m0: float, w: float, T: float) -> float:
    """m(t) = m0 (1 - t / (wT)) for 0 <= t <= wT, else 0 (the paper's easy-sample weight: here the
    easy rows' share of the draws)."""
    if t < 0:
        return m0
    return m0 * (1.0 - t / (w * T)) if t <= w * T else 0.0


def stage_ranges(cfg: ManifestConfig, grounding: bool) -> list[tuple[int, int, int]]:
    """``(stage, first_step, end_step)`` for each stage; end exclusive."""
    g = cfg.grounding_steps if grounding else 0
    out = [(0, 0, g)] if grounding and g > 0 else []
    T = cfg.total_steps - g
    bounds = [g + round(i * T / cfg.stages) for i in range(cfg.stages + 1)]
    out += [(i + 1, bounds[i], bounds[i + 1]) for i in range(cfg.stages)]
    return out


def blocks(cfg: ManifestConfig, ranges: list[tuple[int, int, int]]) -> list[dict[str, Any]]:
    """Recomposition blocks: every K steps and at every stage start, with the primary share and m
    at the block's first step (before the per-stage rules of ``block_mix``)."""
    g = ranges[0][2] if ranges[0][0] == 0 else 0
    cuts = sorted({*range(0, cfg.total_steps, cfg.recompose_every), *(a for _, a, _ in ranges)})
    spans = list(zip(cuts, [*cuts[1:], cfg.total_steps], strict=True))
    stage_of = {a: s for s, a, _ in ranges}
    out, stage = [], ranges[0][0]
    n_cur = sum(1 for a, _ in spans if a >= g)
    i_cur = 0
    T = cfg.total_steps  # the paper's T: the total number of iterations
    for a, b in spans:
        stage = stage_of.get(a, stage)
        blk: dict[str, Any] = {"steps": [a, b], "stage": stage}
        if stage > 0:
            frac = i_cur / (n_cur - 1) if n_cur > 1 else 0.0
            p0, p1 = cfg.primary_share
            # rounded: plan.json is read by people; 1e-12 is far below any sampling effect
            blk["primary_share"] = round(p0 + (p1 - p0) * frac, 12)
            blk["m"] = round(easy_weight(a - g, cfg.m0, cfg.warmup, T), 12)
            i_cur += 1
        out.append(blk)
    return out


def stage_tiers(cfg: ManifestConfig, stage: int) -> list[str]:
    """Tiers a curriculum-stage file holds under ``cfg.schedule`` (stage 0: every tier)."""
    if stage == 0 or cfg.schedule in ("full", "random"):
        return ["easy", "medium", "hard"]
    if cfg.schedule == "easy-only":
        return ["easy"]
    if cfg.schedule == "hard-only":
        return ["hard"]
    if stage == cfg.stages:  # hard enters last (with one stage, that is the first)
        return ["easy", "medium", "hard"]
    return ["easy", "medium"]  # medium from stage 1: it takes the 1 - m(t) before hard is unlocked


def entry_stage(rows: pl.DataFrame, cfg: ManifestConfig) -> pl.Expr:
    """Curriculum: the first stage a row appears in. Easy rows enter at 1, hard rows at N, medium
    rows spread over 1..N-1 by their rank within their pool's medium tier (N - 1 slices, the
    easiest first: stage 1 holds medium rows for the 1 - m(t) share of its draws)."""
    n = cfg.stages
    if cfg.schedule != "curriculum" or n == 1:
        return pl.lit(1)
    r = pl.col("rank").rank("ordinal").over("pool", "tier") - 1
    m = pl.len().over("pool", "tier")
    sub = (r * (n - 1) // m).cast(pl.Int64)
    return pl.when(pl.col("tier") == "easy").then(1).when(pl.col("tier") == "hard").then(n).otherwise(1 + sub)


def block_mix(stage_rows: pl.DataFrame, blk: dict[str, Any], cfg: ManifestConfig) -> dict[str, Any]:
    """Dataset shares and the easy share of one block for the rows of its stage (module docstring)."""
    present = sorted(set(stage_rows["dataset"].unique().to_list()))
    counts = dict(stage_rows.group_by("dataset").len().iter_rows())
    if blk["stage"] == 0 or cfg.schedule == "random":
        shares = {d: round(counts[d] / stage_rows.height, 12) for d in present}
        return {"dataset_share": shares, "easy_share": None, "uniform": True}
    easy = blk["m"] if cfg.schedule == "curriculum" else None
    shares: dict[str, float] = {}
    p = blk["primary_share"]
    others = [d for d in present if d != cfg.primary]
    n_others = sum(counts[d] for d in others)
    if cfg.primary in present and others:
        shares[cfg.primary] = p
        shares.update({d: (1 - p) * counts[d] / n_others for d in others})
    else:
        shares = {d: counts[d] / stage_rows.height for d in present}
    # a dataset that would get no draws (only easy rows once m hit 0) hands its share on
    w = mix_weights(stage_rows, {"dataset_share": shares, "easy_share": easy, "uniform": False})
    mass = dict(
        stage_rows.select("dataset")
        .with_columns(pl.Series("w", w))
        .group_by("dataset")
        .agg(pl.col("w").sum())
        .iter_rows()
    )
    live = {d: s for d, s in shares.items() if mass.get(d, 0) > 0}
    total = sum(live.values())
    shares = {d: (round(live.get(d, 0.0) / total, 12) if total > 0 else 0.0) for d in present}
    return {"dataset_share": shares, "easy_share": easy, "uniform": False}


def mix_weights(stage_rows: pl.DataFrame, mix: dict[str, Any]) -> np.ndarray:
    """Per-row sampling probability under one block's mix; sums to 1.

    Rows are of two kinds, easy and the rest (one kind when ``easy_share`` is None). Kind k takes
    its share (easy_share, or 1 - easy_share) of the draws, split over the datasets holding rows of
    it in proportion to dataset_share, and evenly within a (dataset, kind). So the easy share is
    exact whenever the stage holds both kinds, and the dataset shares whenever every dataset does;
    a kind the stage lacks gives its share to the other.
    """
    if stage_rows.height == 0:
        return np.zeros(0)
    if mix["uniform"]:
        return np.full(stage_rows.height, 1.0 / stage_rows.height)
    e = mix.get("easy_share")
    share = pl.col("dataset").replace_strict(mix["dataset_share"], default=0.0, return_dtype=pl.Float64)
    df = stage_rows.select(
        "dataset",
        ((pl.col("tier") == "easy") if e is not None else pl.lit(True)).alias("easy"),
        share.alias("share"),
    ).with_columns(pl.len().over("dataset", "easy").alias("n"))
    # S_k: the summed dataset shares of the datasets holding rows of kind k
    cells = df.unique(["dataset", "easy"])
    s_kind = dict(cells.group_by("easy").agg(pl.col("share").sum()).iter_rows())
    kinds = {True: 1.0} if e is None else {True: float(e), False: 1.0 - float(e)}
    held = [k for k in kinds if s_kind.get(k, 0.0) > 0]
    if len(held) == 1:
        kinds = {held[0]: 1.0}  # the stage lacks the other kind (or none of its datasets draw)
    k_share = df["easy"].replace_strict(kinds, default=0.0, return_dtype=pl.Float64).to_numpy()
    s_k = df["easy"].replace_strict(s_kind, default=0.0, return_dtype=pl.Float64).to_numpy()
    num = k_share * df["share"].to_numpy()
    den = s_k * df["n"].to_numpy()
    w = np.divide(num, den, out=np.zeros(len(num)), where=den > 0)
    total = w.sum()
    return w / total if total > 0 else w


def weights_at(rows: pl.DataFrame, plan: dict[str, Any], step: int) -> np.ndarray:
    """Sampling weights of a stage file's rows at global ``step`` (the block holding that step)."""
    for blk in plan["blocks"]:
        a, b = blk["steps"]
        if a <= step < b:
            return mix_weights(rows, blk)
    raise ManifestError(f"step {step} outside the plan's 0..{plan['total_steps']}")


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
class Plan:
    stages: dict[int, pl.DataFrame]  # stage -> MANIFEST rows
    plan: dict[str, Any]


def build(rows: pl.DataFrame, cfg: ManifestConfig, source: dict[str, Any] | None = None) -> Plan:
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
    info = []
    order = ["dataset", "tier", "s_diff", "sample_id"]
    for stage, a, b in ranges:
        if stage == 0:
            part = ground
        else:
            part = cur.filter(pl.col("tier").is_in(stage_tiers(cfg, stage)))
            if cfg.schedule == "curriculum":
                part = part.filter(pl.col("_entry") <= stage)
        part = part.sort(order)
        first = next(blk for blk in blks if blk["steps"][0] == a)
        for blk in blks:
            if blk["stage"] == stage:
                empty = {"dataset_share": {}, "easy_share": None, "uniform": True}
                blk.update(block_mix(part, blk, cfg) if part.height else empty)
        w = mix_weights(part, first) if part.height else np.zeros(0)
        stages[stage] = part.with_columns(
            pl.lit(stage, pl.Int32).alias("stage"), pl.Series("weight", w, pl.Float64)
        ).select(ds.MANIFEST.names)
        if part.height == 0:
            notes.append(f"stage {stage} is empty")
        elif cfg.schedule == "curriculum" and stage > 0:
            held = set(part["tier"].unique().to_list())
            if "easy" not in held:
                notes.append(f"stage {stage} holds no easy rows: its other rows take the share m(t) too")
            elif held == {"easy"}:
                notes.append(f"stage {stage} holds only easy rows: they take the share 1 - m(t) too")
        info.append(
            {
                "stage": stage,
                "name": "grounding" if stage == 0 else f"curriculum {stage}",
                "file": f"stage{stage}.parquet",
                "steps": [a, b],
                "rows": part.height,
                "tiers": stage_tiers(cfg, stage),
                "rows_by_dataset": dict(sorted(part.group_by("dataset").len().iter_rows())),
                "rows_by_tier": dict(sorted(part.group_by("tier").len().iter_rows())),
            }
        )
    plan = {
        "plan_version": PLAN_VERSION,
        "schedule": cfg.schedule,
        "params": cfg.as_dict(),
        "total_steps": cfg.total_steps,
        "recompose_every": cfg.recompose_every,
        "curriculum_start": ranges[0][2] if ranges[0][0] == 0 else 0,
        "formulas": {
            "m": "m(t) = m0 * (1 - t / (w * T)) for 0 <= t <= w * T, else 0; t = step - curriculum_start, "
            "T = total_steps (the paper's total iterations), evaluated at each block's first step",
            "easy_share": "curriculum blocks: m, the easy rows' share of each dataset's draws (the stage's "
            "medium and hard rows share 1 - m); null: every row of a dataset alike",
            "primary_share": "primary_share[0] + (primary_share[1] - primary_share[0]) * i / (n - 1) "
            "for curriculum block i of n",
            "row_weight": "dataset_share[dataset] * (easy_share / easy rows of that dataset in the stage, or "
            "(1 - easy_share) / its other rows), renormalised over the rows present (uniform when 'uniform')",
        },
        "splits": chosen,
        "filtered_out": dropped,
        "stages": info,
        "blocks": blks,
        "source": source or {},
        "notes": notes,
    }
    return Plan(stages, plan)


# ----------------------------------------------------------------------------------------------
# the workspace side

ROWS_SQL = """
SELECT t.sample_id, s.dataset, s.split, s.task, i.image_root || '/' || i.file_name AS image_path,
       i.width, i.height, s.prompt_text, s.category, s.boxes, t.tier, t.s_diff,
       t.kept, t.filter_reason, t.pool, t.rank
FROM tiers t JOIN samples s USING (sample_id) JOIN images i USING (image_id)
JOIN score_runs r ON r.run_id = t.run_id
WHERE t.run_id IN (SELECT unnest($runs)) AND t.scorer = $by
-- a sample tiered in several of the runs: its latest run decides, as in the difficulty view
QUALIFY row_number() OVER (PARTITION BY t.sample_id ORDER BY r.finished_at DESC, t.run_id DESC) = 1
"""


def load_rows(con, cfg: ManifestConfig) -> tuple[pl.DataFrame, dict[str, Any]]:
    """The tier rows to build from, and the plan's ``source`` record (score runs + tier runs)."""
    import duckdb

    try:
        return _load_rows(con, cfg)
    except TierError as e:
        raise ManifestError(str(e)) from None
    except duckdb.CatalogException as e:  # a database from before tiers existed
        raise ManifestError(f"no tiers yet ({str(e).splitlines()[0]}): run `curate tier` first") from None


def _records(con, sql: str, params: list) -> list[dict]:
    cur = con.execute(sql, params)
    cols = [d[0] for d in cur.description]
    return [_jsonable(dict(zip(cols, r, strict=True))) for r in cur.fetchall()]


def _load_rows(con, cfg: ManifestConfig) -> tuple[pl.DataFrame, dict[str, Any]]:
    run_ids = [resolve_run(con, r) for r in cfg.run_ids] if cfg.run_ids else [resolve_run(con, None)]
    run_ids = list(dict.fromkeys(run_ids))
    score_runs, tier_runs = [], []
    for run_id in run_ids:
        tr = _records(con, "SELECT * FROM tier_runs WHERE run_id = ? AND scorer = ?", [run_id, cfg.by])
        if not tr:
            raise ManifestError(
                f"score run {run_id} has no tiers by {cfg.by}: run `curate tier --run-id {run_id} --by {cfg.by}` first"
            )
        tier_runs += tr
        score_runs += _records(con, "SELECT * FROM score_runs WHERE run_id = ?", [run_id])
    rows = pl.from_arrow(con.sql(ROWS_SQL, params={"runs": run_ids, "by": cfg.by}).to_arrow_table())
    return rows.sort("sample_id"), {"score_runs": score_runs, "tier_runs": tier_runs}


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if k in ("formulas", "params", "flagged_by_reason") and isinstance(v, str):
            v = json.loads(v)
        elif hasattr(v, "isoformat"):
            v = v.isoformat()
        out[k] = v
    return out


@dataclass
class ManifestOutcome:
    out_dir: Path
    plan: dict[str, Any]
    changed: list[str]  # files written (unchanged files are left alone)


def file_sha256(path: Path) -> str:
    """The digest plan.json records per stage file (and the trainer checks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write(ws: Workspace, built: Plan) -> ManifestOutcome:
    """Stage files, then plan.json last (the completion record). A file whose bytes would not
    change is not touched; stage files of an older, longer plan are removed."""
    out = ws.root / "manifests"
    out.mkdir(parents=True, exist_ok=True)
    changed, staged = [], []
    try:
        for stage, table in built.stages.items():
            path = out / f"stage{stage}.parquet"
            tmp = write_parquet_staged(table.to_arrow(), path, ds.MANIFEST)
            digest = file_sha256(tmp)
            next(s for s in built.plan["stages"] if s["stage"] == stage)["sha256"] = digest
            if path.exists() and file_sha256(path) == digest:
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
    plan = dict(built.plan)
    old = json.loads(plan_path.read_text()) if plan_path.exists() else None
    if old is not None and {k: v for k, v in old.items() if k != "created_at"} == json.loads(
        json.dumps(plan, sort_keys=True, default=str)
    ):
        return ManifestOutcome(out, old, changed)
    plan["created_at"] = now().isoformat()
    write_file_atomic(plan_path, json.dumps(plan, indent=2, sort_keys=True, default=str) + "\n")
    changed.append("plan.json")
    return ManifestOutcome(out, plan, changed)


def run_manifest(ws: Workspace, cfg: ManifestConfig) -> ManifestOutcome:
    with ws.connect(read_only=True) as con:
        rows, source = load_rows(con, cfg)
    return write(ws, build(rows, cfg, source))
