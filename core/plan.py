"""The plan contract: what ``curate manifest`` writes in plan.json and ``train`` reads back.

Both sides import this module: the stage step ranges, the recomposition blocks, m(t), the per-row
mix weights of a block and the reading of plan.json are defined once, so the trainer's draws and
the manifest's ``weight`` column cannot disagree. docs/curation.md ("curate manifest") says what the
schedules are for; the numbers below are what the code needs. plan.json is a frozen ``Plan`` (its
``Stage``s and ``Block``s): ``Plan.to_json`` writes it, ``Plan.from_json`` / ``read_plan`` read it,
a bad key a one-line ``ManifestError`` naming the file and the key.

Steps: ``total_steps`` T holds the grounding stage 0 (``grounding_steps``; none without grounding
rows) and N curriculum stages that split the rest evenly. A block starts every
``recompose_every`` K steps and at every stage start; it fixes the primary dataset's share
(linear from ``primary_share[0]`` to ``[1]`` over the curriculum blocks) and m, evaluated at its
first step t (the curriculum clock, step - grounding_steps): m(t) = m0 (1 - t / (wT)), 0 after wT.
The other curriculum datasets share 1 - primary in proportion to their rows; a dataset a stage
lacks, or one left without draws, hands its share to the others.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from core.errors import CurateError

SCHEDULES = ("curriculum", "full", "random", "easy-only", "hard-only")
GROUNDING = ("refcoco", "refcoco+", "refcocog")
PLAN_VERSION = 2  # 2: blocks carry easy_share (the easy rows' share of draws), not tier_weight
# what each number of a plan means, recorded in plan.json
FORMULAS = {
    "m": "m(t) = m0 * (1 - t / (w * T)) for 0 <= t <= w * T, else 0; t = step - curriculum_start, "
    "T = total_steps (the paper's total iterations), evaluated at each block's first step",
    "easy_share": "curriculum blocks: m, the easy rows' share of each dataset's draws (the stage's "
    "medium and hard rows share 1 - m); null: every row of a dataset alike",
    "primary_share": "primary_share[0] + (primary_share[1] - primary_share[0]) * i / (n - 1) "
    "for curriculum block i of n",
    "row_weight": "dataset_share[dataset] * (easy_share / easy rows of that dataset in the stage, or "
    "(1 - easy_share) / its other rows), renormalised over the rows present (uniform when 'uniform')",
}


class ManifestError(CurateError):
    """A plan that cannot be built or read (no tiers, bad parameters, a stale file): one line."""


@dataclass(frozen=True)
class ManifestConfig:
    """The parameters of ``curate manifest``: plan.json records them as ``params``."""

    schedule: str = "curriculum"
    stages: int = 3
    run_ids: tuple[str, ...] = ()  # score runs whose tiers to use (default: core.views.select_runs)
    model: str | None = None  # only score runs of this model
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
# plan.json as types: ``Plan.to_json`` is the one writer, ``Plan.from_json`` the one reader (and check)


@dataclass(frozen=True)
class Block:
    """A recomposition block: plan steps ``[start, end)`` of one stage and its mix. Curriculum blocks
    (stage > 0) also record the primary share and m at their first step."""

    steps: tuple[int, int]
    stage: int
    primary_share: float | None = None
    m: float | None = None
    dataset_share: dict[str, float] = field(default_factory=dict)
    easy_share: float | None = None  # None: every row of a dataset alike
    uniform: bool = True  # every row of the stage alike (grounding, random)

    def to_dict(self) -> dict[str, Any]:
        return _plain(self, unset=("primary_share", "m"))  # grounding blocks have neither


@dataclass(frozen=True)
class Stage:
    """One stage file of a plan: its plan steps, its rows and the sha256 the trainer checks."""

    stage: int
    name: str
    file: str  # beside plan.json
    steps: tuple[int, int]
    rows: int
    tiers: tuple[str, ...]
    rows_by_dataset: dict[str, int]
    rows_by_tier: dict[str, int]
    sha256: str | None = None  # set when the file is written

    def to_dict(self) -> dict[str, Any]:
        return _plain(self, unset=("sha256",))


@dataclass(frozen=True)
class Plan:
    """What ``curate manifest`` writes in plan.json and ``train`` reads back."""

    schedule: str
    params: ManifestConfig
    total_steps: int
    recompose_every: int
    curriculum_start: int  # the first curriculum step (the grounding stage's end, or 0)
    stages: tuple[Stage, ...]
    blocks: tuple[Block, ...]
    splits: dict[str, str] = field(default_factory=dict)  # dataset -> the split its rows come from
    filtered_out: dict[str, int] = field(default_factory=dict)  # flagged rows left out, per reason
    source: dict[str, Any] = field(default_factory=dict)  # the run selection, score and tier runs
    notes: tuple[str, ...] = ()
    formulas: dict[str, str] = field(default_factory=lambda: dict(FORMULAS))
    plan_version: int = PLAN_VERSION
    created_at: str | None = None  # set when plan.json is written

    def to_dict(self) -> dict[str, Any]:
        return _plain(self, unset=("created_at",)) | {
            "params": self.params.as_dict(),
            "stages": [s.to_dict() for s in self.stages],
            "blocks": [b.to_dict() for b in self.blocks],
        }

    def to_json(self) -> str:
        """The text of plan.json."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, default=str) + "\n"

    @classmethod
    def from_json(cls, data: str | dict[str, Any], file: str | Path = "plan.json") -> Plan:
        """A plan from plan.json's text (or its parsed object), checked key by key: anything else is a
        one-line ``ManifestError`` naming ``file`` and the key."""
        return _read(data, str(file))

    @classmethod
    def read(cls, path: str | Path) -> Plan:
        """plan.json at ``path``, checked (``from_json``)."""
        path = Path(path)
        if not path.is_file():
            raise ManifestError(f"{path}: plan not found")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise ManifestError(f"{path}: not a readable plan.json: {e}") from None
        return cls.from_json(text, path)

    def stage(self, index: int) -> Stage:
        return next(s for s in self.stages if s.stage == index)


read_plan = Plan.read


def _plain(obj, unset: tuple[str, ...] = ()) -> dict[str, Any]:
    """A plan dataclass's fields as JSON data (tuples as lists, dicts copied); the fields in
    ``unset`` are left out while None."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if v is None and f.name in unset:
            continue
        out[f.name] = list(v) if isinstance(v, tuple) else dict(v) if isinstance(v, dict) else v
    return out


REQUIRED = ("total_steps", "stages", "blocks")
_MISSING = object()


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_steps(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_is_int(x) for x in v) and v[0] <= v[1]


def _map_of(ok):
    return lambda v: isinstance(v, dict) and all(isinstance(k, str) and ok(x) for k, x in v.items())


_KINDS = {
    "int": _is_int,
    "str": lambda v: isinstance(v, str),
    "bool": lambda v: isinstance(v, bool),
    "number or null": lambda v: v is None or _is_num(v),
    "str or null": lambda v: v is None or isinstance(v, str),
    "[start, end] steps": _is_steps,
    "object": lambda v: isinstance(v, dict),
    "list": lambda v: isinstance(v, list),
    "list of str": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
    "{name: int}": _map_of(_is_int),
    "{name: number}": _map_of(_is_num),
    "{name: str}": _map_of(lambda x: isinstance(x, str)),
}


class _Keys:
    """Reads one JSON object of a plan: ``get(name, kind)``, a bad or missing key a one-line error."""

    def __init__(self, obj: Any, file: str, at: str = ""):
        self.file, self.at = file, at
        if not isinstance(obj, dict):
            self.fail("", f"is {type(obj).__name__}, expected an object")
        self.obj = obj

    def fail(self, name: str, why: str):
        key = ".".join(k for k in (self.at, name) if k) or "(top level)"
        raise ManifestError(f"{self.file}: plan key {key} {why}: rewrite it with `curate manifest`")

    def get(self, name: str, kind: str, default: Any = _MISSING) -> Any:
        if name not in self.obj:
            if default is _MISSING:
                self.fail(name, "is missing")
            return default
        v = self.obj[name]
        if not _KINDS[kind](v):
            self.fail(name, f"is {json.dumps(v, default=str)[:60]}, expected {kind}")
        return v


def _read(data: str | dict[str, Any], file: str) -> Plan:
    if isinstance(data, str):
        try:
            data = json.loads(data)
        except json.JSONDecodeError as e:
            raise ManifestError(f"{file}: not a readable plan.json: {e}") from None
    missing = [k for k in REQUIRED if not isinstance(data, dict) or k not in data]
    if missing:
        raise ManifestError(f"{file}: plan lacks {', '.join(missing)} (write it with `curate manifest`)")
    if data.get("plan_version", 1) != PLAN_VERSION:
        raise ManifestError(
            f"{file}: plan_version {data.get('plan_version', 1)}, this trainer reads {PLAN_VERSION} (the easy "
            "rows' share of draws follows m(t) block by block since 2): rerun `curate manifest`"
        )
    top = _Keys(data, file)
    return Plan(
        plan_version=top.get("plan_version", "int"),
        schedule=top.get("schedule", "str"),
        params=_params(_Keys(top.get("params", "object"), file, "params")),
        total_steps=top.get("total_steps", "int"),
        recompose_every=top.get("recompose_every", "int"),
        curriculum_start=top.get("curriculum_start", "int"),
        formulas=top.get("formulas", "{name: str}"),
        splits=top.get("splits", "{name: str}"),
        filtered_out=top.get("filtered_out", "{name: int}"),
        stages=tuple(_stage(_Keys(s, file, f"stages[{i}]")) for i, s in enumerate(top.get("stages", "list"))),
        blocks=tuple(_block(_Keys(b, file, f"blocks[{i}]")) for i, b in enumerate(top.get("blocks", "list"))),
        source=top.get("source", "object"),
        notes=tuple(top.get("notes", "list of str")),
        created_at=top.get("created_at", "str or null", None),
    )


def _params(k: _Keys) -> ManifestConfig:
    known = {f.name: f for f in fields(ManifestConfig)}
    for name in k.obj:
        if name not in known:
            k.fail(name, "is not a `curate manifest` parameter")
    values = {n: tuple(v) if isinstance(v, list) else v for n, v in k.obj.items()}
    try:
        return ManifestConfig(**values)
    except (ManifestError, TypeError, ValueError) as e:
        k.fail("", f"holds bad parameters ({str(e).splitlines()[0]})")


def _stage(k: _Keys) -> Stage:
    return Stage(
        stage=k.get("stage", "int"),
        name=k.get("name", "str"),
        file=k.get("file", "str"),
        steps=tuple(k.get("steps", "[start, end] steps")),
        rows=k.get("rows", "int"),
        tiers=tuple(k.get("tiers", "list of str")),
        rows_by_dataset=k.get("rows_by_dataset", "{name: int}"),
        rows_by_tier=k.get("rows_by_tier", "{name: int}"),
        sha256=k.get("sha256", "str or null", None),
    )


def _block(k: _Keys) -> Block:
    return Block(
        steps=tuple(k.get("steps", "[start, end] steps")),
        stage=k.get("stage", "int"),
        primary_share=k.get("primary_share", "number or null", None),
        m=k.get("m", "number or null", None),
        dataset_share=k.get("dataset_share", "{name: number}"),
        easy_share=k.get("easy_share", "number or null"),
        uniform=k.get("uniform", "bool"),
    )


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


def blocks(cfg: ManifestConfig, ranges: list[tuple[int, int, int]]) -> list[Block]:
    """Recomposition blocks: every K steps and at every stage start, with the primary share and m
    at the block's first step (their mix is ``block_mix``'s, once the stage's rows are known)."""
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
        blk = Block(steps=(a, b), stage=stage)
        if stage > 0:
            frac = i_cur / (n_cur - 1) if n_cur > 1 else 0.0
            p0, p1 = cfg.primary_share
            # rounded: plan.json is read by people; 1e-12 is far below any sampling effect
            blk = replace(
                blk,
                primary_share=round(p0 + (p1 - p0) * frac, 12),
                m=round(easy_weight(a - g, cfg.m0, cfg.warmup, T), 12),
            )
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


def block_mix(stage_rows: pl.DataFrame, blk: Block, cfg: ManifestConfig) -> Block:
    """The block with the dataset shares and easy share of the rows of its stage (module docstring)."""
    if stage_rows.height == 0:
        return replace(blk, dataset_share={}, easy_share=None, uniform=True)
    present = sorted(set(stage_rows["dataset"].unique().to_list()))
    counts = dict(stage_rows.group_by("dataset").len().iter_rows())
    if blk.stage == 0 or cfg.schedule == "random":
        shares = {d: round(counts[d] / stage_rows.height, 12) for d in present}
        return replace(blk, dataset_share=shares, easy_share=None, uniform=True)
    easy = blk.m if cfg.schedule == "curriculum" else None
    shares: dict[str, float] = {}
    p = blk.primary_share
    others = [d for d in present if d != cfg.primary]
    n_others = sum(counts[d] for d in others)
    if cfg.primary in present and others:
        shares[cfg.primary] = p
        shares.update({d: (1 - p) * counts[d] / n_others for d in others})
    else:
        shares = {d: counts[d] / stage_rows.height for d in present}
    # a dataset that would get no draws (only easy rows once m hit 0) hands its share on
    w = mix_weights(stage_rows, replace(blk, dataset_share=shares, easy_share=easy, uniform=False))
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
    return replace(blk, dataset_share=shares, easy_share=easy, uniform=False)


def mix_weights(stage_rows: pl.DataFrame, mix: Block) -> np.ndarray:
    """Per-row sampling probability under one block's mix; sums to 1.

    Rows are of two kinds, easy and the rest (one kind when ``easy_share`` is None). Kind k takes
    its share (easy_share, or 1 - easy_share) of the draws, split over the datasets holding rows of
    it in proportion to dataset_share, and evenly within a (dataset, kind). So the easy share is
    exact whenever the stage holds both kinds, and the dataset shares whenever every dataset does;
    a kind the stage lacks gives its share to the other.
    """
    if stage_rows.height == 0:
        return np.zeros(0)
    if mix.uniform:
        return np.full(stage_rows.height, 1.0 / stage_rows.height)
    e = mix.easy_share
    share = pl.col("dataset").replace_strict(dict(mix.dataset_share), default=0.0, return_dtype=pl.Float64)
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


def weights_at(rows: pl.DataFrame, plan: Plan, step: int) -> np.ndarray:
    """Sampling weights of a stage file's rows at global ``step`` (the block holding that step)."""
    for blk in plan.blocks:
        a, b = blk.steps
        if a <= step < b:
            return mix_weights(rows, blk)
    raise ManifestError(f"step {step} outside the plan's 0..{plan.total_steps}")


def file_sha256(path: Path) -> str:
    """The digest plan.json records per stage file (and the trainer checks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
