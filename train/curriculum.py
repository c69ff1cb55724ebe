"""Which manifest rows GRPO (and the SFT baseline) sample at step t: stages, mix recomposition blocks,
the easy weight m(t).

A ``Curriculum`` is a list of stages in step order; each stage owns its rows (one manifest file)
and a list of blocks, and each block fixes the rows' sampling probabilities for a step range.

| input                    | stages                                   | weights                            |
| ------------------------ | ---------------------------------------- | ---------------------------------- |
| ``--manifest F``         | one, every step                          | the file's ``weight`` column       |
| ``--manifest A --manifest B`` | in the order given, equal step shares | each file's ``weight`` column      |
| ``--plan plan.json``     | the plan's stages and step ranges        | recomposed per plan block (below)  |
| rows in hand (``train sft --dataset``) | one, every step            | the rows' ``weight``               |

A plan (written by ``curate manifest``) holds the stage files, their step ranges, and a block every
K steps with that block's dataset shares and easy share m(t). Reading and checking it and the
weights of a block are ``core.plan``'s, the contract the manifest is written by, so the trainer
and the manifest cannot disagree; a plan of another ``plan_version`` is refused. When the run's ``max_steps`` differs from the plan's ``total_steps`` every range is scaled
to the run (plan step p -> round(p * max_steps / total_steps)): a 60-step smoke run walks the same
curriculum as the 5,000-step one, faster.

An empty stage (the plan notes it) hands its steps to the stage before it (or, for the first, to
the one after). Each stage file is checked against the plan's sha256, so a manifest rewritten after
its plan is caught at start.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from core.plan import Block as PlanBlock
from core.plan import ManifestError, Plan, file_sha256, mix_weights
from train.data import DataError, Example, load_manifest


@dataclass(frozen=True)
class Block:
    """Steps [start, end) of the run and the probability of each of its stage's rows there.

    weights: [n_rows] float64, sums to 1. ``info``: what the plan says of the block (dataset
    shares, tier weights, m, the primary share), for the run's record.
    """

    start: int
    end: int
    weights: np.ndarray
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    index: int
    name: str
    source: str
    examples: list[Example]
    start: int
    end: int
    blocks: list[Block]


@dataclass
class Curriculum:
    stages: list[Stage]
    total_steps: int
    notes: list[str] = field(default_factory=list)

    def at(self, step: int) -> tuple[Stage, Block]:
        """The stage and block holding ``step`` (0-based)."""
        for st in self.stages:
            if st.start <= step < st.end:
                for b in st.blocks:
                    if b.start <= step < b.end:
                        return st, b
        raise ValueError(f"step {step} is outside the curriculum's 0..{self.total_steps}")

    def describe(self) -> dict[str, Any]:
        """The resolved schedule in run steps (written beside the run as curriculum.json)."""
        return {
            "total_steps": self.total_steps,
            "notes": self.notes,
            "stages": [
                {
                    "stage": s.index,
                    "name": s.name,
                    "source": s.source,
                    "rows": len(s.examples),
                    "steps": [s.start, s.end],
                    "blocks": [{"steps": [b.start, b.end], **b.info} for b in s.blocks],
                }
                for s in self.stages
            ],
        }


def _normalised(w: np.ndarray, where: str) -> np.ndarray:
    w = np.where(np.isfinite(w), np.maximum(w, 0.0), 0.0)
    total = w.sum()
    if not len(w) or total <= 0:
        raise DataError(f"{where}: no row has a positive sampling weight")
    return w / total


def _bounds(n: int, total: int) -> list[int]:
    return [round(i * total / n) for i in range(n + 1)]


# ----------------------------------------------------------------------------------------------
# the one entry point of both recipes
def load_curriculum(
    plan: str | Path | None, manifests: Sequence[str | Path], total_steps: int, check_images: bool = True
) -> Curriculum:
    """The schedule of ``--plan`` or of the ``--manifest`` files, over ``total_steps``: what `train run`
    and `train sft` both read, so that with the same seed and prompts per step they draw the same rows."""
    if plan:
        return from_plan(plan, total_steps, check_images=check_images)
    return from_manifests(manifests, total_steps, check_images=check_images)


def from_examples(examples: Sequence[Example], total_steps: int, name: str = "rows") -> Curriculum:
    """One stage of rows already in hand, every step, weighted by their ``weight``."""
    if not examples:
        raise DataError(f"{name}: no rows to train on")
    if total_steps < 1:
        raise DataError(f"{name}: total steps must be >= 1")
    w = _normalised(np.array([e.weight for e in examples], dtype=np.float64), name)
    block = Block(0, total_steps, w, {"weights": "rows"})
    return Curriculum([Stage(1, name, name, list(examples), 0, total_steps, [block])], total_steps)


# ----------------------------------------------------------------------------------------------
# --manifest
def from_manifests(
    manifests: Sequence[str | Path], total_steps: int, check_images: bool = True
) -> Curriculum:
    """Stages in the order given, equal step shares, each weighted by its file's ``weight``."""
    if not manifests:
        raise DataError("no manifest given")
    if total_steps < len(manifests):
        raise DataError(f"{len(manifests)} manifests need at least as many steps (max_steps {total_steps})")
    cuts = _bounds(len(manifests), total_steps)
    stages = []
    for i, path in enumerate(manifests):
        rows = load_manifest(path, check_images=check_images)
        if not rows:
            raise DataError(f"{path}: manifest has no rows")
        w = _normalised(np.array([r.weight for r in rows], dtype=np.float64), str(path))
        a, b = cuts[i], cuts[i + 1]
        stages.append(
            Stage(i + 1, Path(path).stem, str(path), rows, a, b, [Block(a, b, w, {"weights": "manifest"})])
        )
    return Curriculum(stages, total_steps)


# ----------------------------------------------------------------------------------------------
# --plan
def block_weights(examples: Sequence[Example], blk: PlanBlock, where: str) -> np.ndarray:
    """A plan block's row probabilities, computed by the plan's own ``mix_weights``."""
    rows = pl.DataFrame(
        {"dataset": [e.dataset for e in examples], "tier": [e.tier for e in examples]},
        schema={"dataset": pl.String, "tier": pl.String},
    )
    try:
        w = mix_weights(rows, blk)
    except (KeyError, ValueError, pl.exceptions.PolarsError) as e:
        raise DataError(f"{where}: cannot apply block {list(blk.steps)}: {str(e).splitlines()[0]}") from None
    return _normalised(np.asarray(w, dtype=np.float64), f"{where} block {list(blk.steps)}")


# what a run's record (curriculum.json) keeps of a plan block
BLOCK_INFO = ("primary_share", "m", "dataset_share", "easy_share")


def from_plan(path: str | Path, total_steps: int | None = None, check_images: bool = True) -> Curriculum:
    """The plan's stages and blocks, scaled to ``total_steps`` (None: the plan's own length)."""
    path = Path(path)
    try:
        plan = Plan.read(path)
    except ManifestError as e:  # the trainer's own error: its CLI and callers catch DataError
        raise DataError(str(e)) from None
    plan_total = plan.total_steps
    total = plan_total if total_steps is None else int(total_steps)
    if total < 1 or plan_total < 1:
        raise DataError(f"{path}: total steps must be >= 1")

    def scale(p: int) -> int:
        return round(int(p) * total / plan_total)

    notes: list[str] = []
    built: list[Stage] = []
    for info in sorted(plan.stages, key=lambda s: s.steps[0]):
        file = path.parent / info.file
        where = str(file)
        if info.sha256 and file.is_file() and file_sha256(file) != info.sha256:
            raise DataError(
                f"{file}: changed since {path.name} was written (sha256 differs): rerun `curate manifest`"
            )
        a, b = scale(info.steps[0]), scale(info.steps[1])
        if b <= a:
            notes.append(f"stage {info.stage} has no steps at max_steps {total}: skipped")
            continue
        rows = load_manifest(file, check_images=check_images) if info.rows else []
        blocks = []
        for blk in plan.blocks:
            if blk.stage != info.stage:
                continue
            ba, bb = max(a, scale(blk.steps[0])), min(b, scale(blk.steps[1]))
            if bb <= ba:
                continue
            w = block_weights(rows, blk, where) if rows else np.zeros(0)
            keep = {k: v for k, v in blk.to_dict().items() if k in BLOCK_INFO}
            blocks.append(Block(ba, bb, w, {"plan_steps": list(blk.steps), **keep}))
        if not blocks or blocks[0].start != a or blocks[-1].end != b:
            raise DataError(
                f"{path}: the blocks of stage {info.stage} do not cover its steps {list(info.steps)}"
            )
        built.append(Stage(info.stage, info.name, where, rows, a, b, blocks))
    stages = _absorb_empty(built, notes)
    if not stages:
        raise DataError(f"{path}: every stage is empty")
    if stages[0].start != 0 or stages[-1].end != total:
        raise DataError(f"{path}: the stages do not cover steps 0..{plan_total}")
    return Curriculum(stages, total, notes + list(plan.notes))


def _absorb_empty(stages: list[Stage], notes: list[str]) -> list[Stage]:
    """Give each empty stage's steps to the stage before it (or the first one after it)."""
    out: list[Stage] = []
    pending: Stage | None = None  # empty stages before the first non-empty one
    for st in stages:
        if st.examples:
            if pending is not None:
                first = dataclasses.replace(st.blocks[0], start=pending.start)
                st = dataclasses.replace(st, start=pending.start, blocks=[first, *st.blocks[1:]])
                pending = None
            out.append(st)
            continue
        if out:
            prev = out[-1]
            last = dataclasses.replace(prev.blocks[-1], end=st.end)
            out[-1] = dataclasses.replace(prev, end=st.end, blocks=[*prev.blocks[:-1], last])
            notes.append(
                f"stage {st.index} is empty: stage {prev.index} continues over steps {st.start}..{st.end}"
            )
        else:
            pending = st if pending is None else dataclasses.replace(pending, end=st.end)
            notes.append(f"stage {st.index} is empty: its steps {st.start}..{st.end} go to the next stage")
    return out


# ----------------------------------------------------------------------------------------------
# sampling
class CurriculumSampler:
    """Prompts drawn with replacement from the current stage with the current block's weights.

    Every process draws the same global batch from the same seed and keeps its own slice, so the
    data a step sees does not depend on the number of processes. The state (a numpy Generator) is
    checkpointed: a resumed run draws the batches the uninterrupted run would have.
    """

    def __init__(self, curriculum: Curriculum, seed: int):
        self.curriculum = curriculum
        self.rng = np.random.default_rng(seed)

    def draw(self, step: int, n: int) -> list[Example]:
        stage, block = self.curriculum.at(step)
        idx = self.rng.choice(len(stage.examples), size=n, p=block.weights)
        return [stage.examples[i] for i in idx]

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state
