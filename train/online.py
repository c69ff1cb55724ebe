"""`train run`'s record of what it trained on, and the curriculum that re-estimates itself from it.

Three pieces, each used by train/grpo.py at one call site:

``OnlineSampler``  draws each step's prompts. ``--curriculum offline`` (the default) draws exactly as
                   ``CurriculumSampler`` does (the same generator, the same calls). ``online``: the
                   plan's slots stay (the block's mass per (dataset, tier) of its stage), but the
                   samples that fill a (dataset, tier) slot are the run's samples *currently* in that
                   tier, less the deferred and quarantined ones.
``OnlineState``    per sample: the offline S_diff as the prior, updated from every group trained on
                   by the offline definitions (``core.difficulty``), recency-weighted (an EMA);
                   online runs re-tier with hysteresis at boundaries, defer samples without learning
                   signal (capped) and quarantine those whose answers agree with each other but not
                   with the label. Its whole state rides in the sampler's checkpoint state.
``Recorder``       writes each step's groups (``train_rollouts``), the changed states
                   (``train_difficulty``) and the decisions (``train_events``) as Parquet parts under
                   ``<run>/record/`` (atomic, one writer each), prunes the parts after the checkpoint
                   a resume starts from, and folds them into the workspace database (``fold``).

docs/training.md ("Online difficulty") defines every rule; the tables are data_schemas'. Over 500
lines because the three pieces share one state (``OnlineState``) and its checkpoint format.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

import data_schemas as ds
from core.difficulty import PASS_IOU, s_diff_frame
from core.errors import CurateError
from core.rewards import match_iou
from core.workspace import Workspace, now, read_parquet, replace_rows, write_parquet
from train.curriculum import Curriculum, CurriculumSampler
from train.data import Example

TIERS = ("easy", "medium", "hard")
RECORD = "record"  # <run>/record/: the parts
_PART = re.compile(r"^(rollouts|state|events)-(\d{6})(?:-(\d{3}))?\.parquet$")


# ----------------------------------------------------------------------------------------------
# one group's evidence
@dataclass(frozen=True)
class Group:
    """One prompt's G answers at one step, summarised by the offline definitions."""

    slot: int  # position in the step's global batch
    sample_id: str
    iou_mean: float
    iou_var: float
    iou_max: float
    iou_min: float
    p_sem: float
    s_diff: float
    parsed_share: float
    zero_spread: bool  # the trainer's own rule (core.rewards.no_spread): every advantage 0
    consensus: float | None  # mean pairwise IoU of the parsed answers' boxes; None if < 2 parsed


def consensus(boxes: Sequence[np.ndarray]) -> float | None:
    """Mean pairwise one-to-one matched IoU of the parsed answers' boxes (as `curate tier` reads)."""
    if len(boxes) < 2:
        return None
    vals = [
        match_iou(a, b) if len(a) and len(b) else 0.0 for i, a in enumerate(boxes) for b in boxes[i + 1 :]
    ]
    return float(np.mean(vals))


@dataclass(frozen=True)
class AgreementRule:
    """Label-noise evidence from one group: the answers agree with each other (consensus >=
    ``agree``), enough of them parsed (>= ``min_parsed``), and every one misses the label (max IoU
    < ``miss``). The same numbers as `curate tier`'s label_noise filter, without its confidence
    test (a policy in training is rarely confident yet)."""

    agree: float = 0.7
    miss: float = 0.3
    min_parsed: float = 0.75

    def __call__(self, g: Group) -> str | None:
        if g.consensus is None or g.parsed_share < self.min_parsed:
            return None
        if g.consensus >= self.agree and g.iou_max < self.miss:
            return f"answers_agree_off_label (consensus {g.consensus:.2f}, max IoU {g.iou_max:.2f})"
        return None


# The hook for the label-quality score of curate/label_quality.py (scores.label_quality): a callable
# Group -> reason or None. Replace it (OnlineState(label_check=...)) with one that reads that score.
LabelCheck = Callable[[Group], "str | None"]
DEFAULT_LABEL_CHECK: LabelCheck = AgreementRule()


def group_rows(batches, first_slot: int, step: int, run_id: str, cfg) -> tuple[pa.Table, list[Group]]:
    """This process's answers of one step as ``train_rollouts`` rows, and one ``Group`` per prompt.
    ``batches``: the step's micro-batches (train.rollout.RolloutBatch, advantages set), in slot order."""
    g = cfg.group_size
    rows: dict[str, list] = {n: [] for n in ds.TRAIN_ROLLOUTS.names}
    seen: dict[str, int] = {}
    slot = first_slot
    boxes_of: dict[int, list[np.ndarray]] = {}
    zero: dict[int, bool] = {}
    sample_of: dict[int, str] = {}
    for b in batches:
        adv = b.advantages.detach().cpu().reshape(-1).tolist()
        rew = b.rewards.detach().cpu().reshape(-1).tolist()
        iou = b.iou.detach().cpu().reshape(-1).tolist()
        fmt = b.fmt.detach().cpu().reshape(-1).tolist()
        mlp = b.mean_logp.detach().cpu().tolist() if b.mean_logp is not None else [None] * len(adv)
        fin = b.finished.detach().cpu().tolist()
        ntok = b.mask.sum(-1).detach().cpu().tolist()
        zs = b.zero_spread.detach().cpu().tolist()
        for p, ex in enumerate(b.examples):
            k0 = seen.get(ex.sample_id, 0)
            seen[ex.sample_id] = k0 + g
            sample_of[slot], zero[slot], boxes_of[slot] = ex.sample_id, bool(zs[p]), []
            for j in range(g):
                r = p * g + j
                text, s = b.answers[r]
                lp = mlp[r]
                rows["run_id"].append(run_id)
                rows["step"].append(step)
                rows["sample_id"].append(ex.sample_id)
                rows["k"].append(k0 + j)
                rows["text"].append(text)
                rows["parsed_ok"].append(bool(s.ok))
                rows["boxes"].append(s.boxes.tolist() if s.ok else [])
                rows["iou"].append(float(iou[r]))
                rows["mean_logprob"].append(float(lp) if lp is not None and math.isfinite(lp) else None)
                rows["reward"].append(float(rew[r]) if math.isfinite(rew[r]) else None)
                rows["advantage"].append(float(adv[r]))
                rows["slot"].append(slot)
                rows["format"].append(float(fmt[r]))
                rows["label_ok"].append(bool(s.label_ok))
                rows["n_tokens"].append(int(ntok[r]))
                rows["truncated"].append(not bool(fin[r]))
                if s.ok:
                    boxes_of[slot].append(np.asarray(s.boxes, dtype=np.float64).reshape(-1, 4))
            slot += 1
    table = pa.table(rows, schema=ds.TRAIN_ROLLOUTS)
    if not table.num_rows:
        return table, []
    frame = pl.from_arrow(table).with_columns(pl.col("slot").cast(pl.String).alias("sample_id"))
    stats = s_diff_frame(frame)  # the offline definitions, one row per slot
    extra = frame.group_by("sample_id", maintain_order=True).agg(
        pl.col("iou").min().alias("iou_min"), pl.col("parsed_ok").cast(pl.Float64).mean().alias("parsed")
    )
    groups = []
    for st, ex in zip(stats.iter_rows(named=True), extra.iter_rows(named=True), strict=True):
        s = int(st["sample_id"])
        groups.append(
            Group(
                slot=s,
                sample_id=sample_of[s],
                iou_mean=st["iou_mean"],
                iou_var=st["iou_var"],
                iou_max=st["iou_max"],
                iou_min=ex["iou_min"],
                p_sem=st["p_sem"],
                s_diff=st["s_diff"],
                parsed_share=ex["parsed"],
                zero_spread=zero[s],
                consensus=consensus(boxes_of[s]),
            )
        )
    return table, groups


# ----------------------------------------------------------------------------------------------
# the per-sample state
@dataclass
class SampleState:
    sample_id: str
    dataset: str
    offline_s_diff: float
    offline_tier: str
    online_s_diff: float
    tier: str
    online_iou_mean: float | None = None
    online_iou_var: float | None = None
    online_p_sem: float | None = None
    n_updates: int = 0
    last_step: int = 0
    status: str = "active"  # active, deferred, quarantined
    reason: str | None = None
    deferred_until: int | None = None
    n_deferrals: int = 0
    zero_streak: int = 0
    rollouts_saved: float = 0.0
    suspect: str | None = None  # the label check's reason on the latest group

    def touched(self) -> bool:
        return (
            self.n_updates > 0
            or self.status != "active"
            or self.tier != self.offline_tier
            or bool(self.rollouts_saved)
        )


def ema(old: float | None, new: float, a: float) -> float:
    """The recency weighting: the newest group weighs ``a``, each older one (1 - a) times less."""
    return new if old is None else (1.0 - a) * old + a * new


class OnlineState:
    """Every sample of the run (the union of the stages' rows, first occurrence), its state, and
    the rules that change it. ``online`` False: statistics only (the offline curriculum)."""

    def __init__(self, curriculum: Curriculum, cfg, label_check: LabelCheck = DEFAULT_LABEL_CHECK):
        self.cfg, self.curriculum, self.label_check = cfg, curriculum, label_check
        self.online = cfg.curriculum == "online"
        self.pool: list[Example] = []
        self.index: dict[str, int] = {}
        for st in curriculum.stages:
            for e in st.examples:
                if e.sample_id not in self.index:
                    self.index[e.sample_id] = len(self.pool)
                    self.pool.append(e)
        self.states = [
            SampleState(e.sample_id, e.dataset, float(e.s_diff), e.tier, float(e.s_diff), e.tier)
            for e in self.pool
        ]
        # each dataset's offline tier shares: a re-tier keeps them (quantiles, as `curate tier` cuts)
        self.shares: dict[str, dict[str, float]] = {}
        for d in {e.dataset for e in self.pool}:
            tiers = [e.tier for e in self.pool if e.dataset == d and e.tier in TIERS]
            self.shares[d] = {t: tiers.count(t) / len(tiers) for t in TIERS} if tiers else {}
        starts = sorted({s.start for s in curriculum.stages if s.start > 0})
        every = range(cfg.retier_every, curriculum.total_steps, cfg.retier_every) if cfg.retier_every else []
        self.boundaries = sorted(set(starts) | set(every)) if self.online else []
        self.last_retier = 0
        self.events: list[dict] = []  # this step's decisions, taken by the Recorder
        self.changed: dict[int, Group | None] = {}  # this step's changed samples (and their group)
        self._mass: dict[tuple[int, int], dict[tuple[str, str], float]] = {}

    # -- updates from the groups
    def update(self, step: int, groups: Sequence[Group]) -> None:
        """Fold one step's groups (all processes', in slot order) into the state."""
        a = self.cfg.online_ema
        for g in groups:
            i = self.index[g.sample_id]
            s = self.states[i]
            s.online_s_diff = ema(s.online_s_diff, g.s_diff, a)  # the prior counts as the first value
            s.online_iou_mean = ema(s.online_iou_mean, g.iou_mean, a)
            s.online_iou_var = ema(s.online_iou_var, g.iou_var, a)
            s.online_p_sem = ema(s.online_p_sem, g.p_sem, a)
            s.n_updates += 1
            s.last_step = step
            s.zero_streak = s.zero_streak + 1 if g.zero_spread else 0
            if not g.zero_spread:
                s.n_deferrals = 0
            s.suspect = self.label_check(g)
            self.changed[i] = g
            if self.online and s.status == "active" and s.zero_streak >= self.cfg.defer_after:
                self._defer(i, step, g)

    def _defer(self, i: int, step: int, g: Group) -> None:
        s = self.states[i]
        if s.n_deferrals >= self.cfg.defer_cap:
            if s.n_deferrals == self.cfg.defer_cap:  # said once: it is drawn as usual from now on
                self._event(step, i, "defer_cap", s.tier, s.tier, f"{s.n_deferrals} deferrals in a row")
                s.n_deferrals += 1
            return
        if g.iou_min >= PASS_IOU:
            why = "no_signal_right"
        elif g.iou_max < PASS_IOU:
            why = "no_signal_wrong"
        else:
            why = "no_signal"
        s.status, s.reason = "deferred", f"{why} ({s.zero_streak} group(s) without spread)"
        s.deferred_until = step + 1 + self.cfg.defer_steps
        s.n_deferrals += 1
        self._event(step, i, "defer", s.tier, s.tier, s.reason)

    def _event(self, step: int, i: int, event: str, a: str | None, b: str | None, reason: str | None) -> None:
        s = self.states[i]
        self.events.append(
            dict(
                step=step,
                sample_id=s.sample_id,
                event=event,
                from_tier=a,
                to_tier=b,
                s_diff=s.online_s_diff,
                reason=reason,
            )
        )
        self.changed.setdefault(i, None)

    # -- before a step's draw
    def prepare(self, step: int) -> None:
        """At 1-based ``step``, before its draw: end the deferrals that are over, re-tier at a boundary."""
        if not self.online:
            return
        for i, s in enumerate(self.states):
            if s.status == "deferred" and s.deferred_until is not None and s.deferred_until <= step:
                s.status, s.reason, s.deferred_until = "active", None, None
                self._event(step, i, "retry", s.tier, s.tier, f"deferral over ({s.n_deferrals} in a row)")
        due = [b for b in self.boundaries if self.last_retier < b <= step - 1]
        if due:
            self.retier(step)
            self.last_retier = step - 1

    def retier(self, step: int) -> None:
        """Quantile cuts of the current online S_diff per dataset, at the offline tier shares; a
        sample crosses a cut only by more than ``hysteresis``; a label suspect that would be (or
        stay) hard is quarantined instead."""
        h = self.cfg.hysteresis
        for d, shares in self.shares.items():
            if not shares:
                continue
            idx = [
                i
                for i, s in enumerate(self.states)
                if s.dataset == d and s.tier in TIERS and s.status != "quarantined"
            ]
            if not idx:
                continue
            idx.sort(key=lambda i: (self.states[i].online_s_diff, self.states[i].sample_id))
            v = [self.states[i].online_s_diff for i in idx]
            m = len(idx)
            n_easy = int(math.floor(shares["easy"] * m + 0.5))
            n_hard = int(math.floor(shares["hard"] * m + 0.5))
            n_hard = min(n_hard, m - n_easy)
            lo = (
                (v[n_easy - 1] + v[n_easy]) / 2
                if 0 < n_easy < m
                else (-math.inf if n_easy == 0 else math.inf)
            )
            j = m - n_hard
            hi = (v[j - 1] + v[j]) / 2 if 0 < j < m else (math.inf if n_hard == 0 else -math.inf)
            cuts = (lo, hi)  # easy | medium at lo, medium | hard at hi
            for pos, i in enumerate(idx):
                s = self.states[i]
                raw = 0 if pos < n_easy else (2 if pos >= m - n_hard else 1)
                cur = TIERS.index(s.tier)
                new = cur
                if raw > cur:  # harder: past each cut by the margin
                    new = max(
                        [t for t in range(cur + 1, raw + 1) if s.online_s_diff > cuts[t - 1] + h], default=cur
                    )
                elif raw < cur:
                    new = min([t for t in range(raw, cur) if s.online_s_diff < cuts[t] - h], default=cur)
                if new == 2 and s.suspect:
                    s.status, s.reason, s.deferred_until = "quarantined", s.suspect, None
                    self._event(step, i, "quarantine", s.tier, None, s.suspect)
                    continue
                if new != cur:
                    s.tier = TIERS[new]
                    self._event(step, i, "promote" if new > cur else "demote", TIERS[cur], TIERS[new], None)

    # -- the draw's weights
    def weights(self, step0: int) -> tuple[np.ndarray, np.ndarray]:
        """(draw probabilities over the pool, the same without deferral) at 0-based ``step0``."""
        stage, block = self.curriculum.at(step0)
        key = (stage.index, block.start)
        if key not in self._mass:
            mass: dict[tuple[str, str], float] = {}
            for e, w in zip(stage.examples, block.weights, strict=True):
                mass[(e.dataset, e.tier)] = mass.get((e.dataset, e.tier), 0.0) + float(w)
            self._mass[key] = mass
        mass = self._mass[key]
        cells = [(s.dataset, s.tier) for s in self.states]
        live = np.array([s.status == "active" for s in self.states])
        kept = np.array([s.status != "quarantined" for s in self.states])

        def spread(ok: np.ndarray) -> np.ndarray:
            count: dict[tuple[str, str], int] = {}
            for c, o in zip(cells, ok, strict=True):
                if o:
                    count[c] = count.get(c, 0) + 1
            w = np.array([mass.get(c, 0.0) / count[c] if o else 0.0 for c, o in zip(cells, ok, strict=True)])
            t = w.sum()
            return w / t if t > 0 else w

        return spread(live), spread(kept)

    # -- checkpoint
    def state(self) -> dict:
        return {
            "last_retier": self.last_retier,
            "samples": {s.sample_id: asdict(s) for s in self.states if s.touched()},
        }

    def load_state(self, d: dict) -> None:
        self.last_retier = int(d.get("last_retier", 0))
        for sid, row in d.get("samples", {}).items():
            if sid in self.index:
                self.states[self.index[sid]] = SampleState(**row)

    def rows(self, step: int, run_id: str, indices) -> pa.Table:
        """``train_difficulty`` rows of ``indices`` at ``step`` (their group when updated then)."""
        out = []
        for i in indices:
            s, g = self.states[i], self.changed.get(i)
            out.append(
                dict(
                    run_id=run_id,
                    step=step,
                    **{k: v for k, v in asdict(s).items() if k != "suspect"},
                    group_iou_mean=g.iou_mean if g else None,
                    group_iou_var=g.iou_var if g else None,
                    group_p_sem=g.p_sem if g else None,
                    group_s_diff=g.s_diff if g else None,
                    group_zero_spread=g.zero_spread if g else None,
                    group_consensus=g.consensus if g else None,
                )
            )
        return pa.Table.from_pylist(out, schema=ds.TRAIN_DIFFICULTY)


# ----------------------------------------------------------------------------------------------
# the sampler
class OnlineSampler:
    """The trainer's sampler. Offline: ``CurriculumSampler``'s draws, unchanged. Online: the same
    generator draws from the pool with ``OnlineState.weights`` (the block's weights where every
    candidate is deferred or quarantined). Its state (checkpointed) holds the online state."""

    def __init__(self, curriculum: Curriculum, cfg, label_check: LabelCheck = DEFAULT_LABEL_CHECK):
        self.base = CurriculumSampler(curriculum, cfg.seed)
        self.online = OnlineState(curriculum, cfg, label_check)
        self.group_size = cfg.group_size

    @property
    def rng(self):
        return self.base.rng

    def draw(self, step: int, n: int) -> list[Example]:
        st = self.online
        if not st.online:
            return self.base.draw(step, n)
        st.prepare(step + 1)
        w, w_all = st.weights(step)
        if w.sum() <= 0:  # every candidate held back: the plan's own rows
            return self.base.draw(step, n)
        for i, s in enumerate(st.states):
            if s.status == "deferred" and w_all[i] > 0:
                s.rollouts_saved += n * self.group_size * float(w_all[i])  # expected answers not drawn
                st.changed.setdefault(i, None)
        idx = self.rng.choice(len(st.pool), size=n, p=w)
        return [st.pool[i] for i in idx]

    def state(self) -> dict:
        return {"rng": self.base.state(), "online": self.online.state()}

    def load_state(self, state: dict) -> None:
        if "rng" in state and "online" in state:
            self.base.load_state(state["rng"])
            self.online.load_state(state["online"])
        else:  # a checkpoint from before the online state: the generator alone
            self.base.load_state(state)


# ----------------------------------------------------------------------------------------------
# the record on disk, and its fold into the workspace
def _gather(acc, obj: list) -> list:
    if acc.num_processes == 1:
        return obj
    from accelerate.utils import gather_object

    return gather_object(obj)


class Recorder:
    """``<run>/record/{rollouts-S-R,state-S,events-S}.parquet`` for every step S (R: the process),
    each written atomically (temp file + rename); the state and events by process 0 only (events
    only where there are some). Parts are fsync'd at each checkpoint step, before the checkpoint
    that counts on them: a kill loses nothing the page cache holds, a power cut nothing a
    checkpoint needs (a part a step after it is pruned and written again anyway)."""

    def __init__(self, run_dir: Path, cfg, acc, sampler: OnlineSampler, start: int, resume: bool):
        self.dir = Path(run_dir) / RECORD
        self.run_dir, self.cfg, self.acc, self.sampler = Path(run_dir), cfg, acc, sampler
        self.enabled = cfg.record_rollouts
        self.workspace = Workspace(Path(cfg.runs_dir).parent)
        self._unsynced: list[Path] = []
        if not self.enabled:
            return
        if acc.is_main_process:
            self.dir.mkdir(parents=True, exist_ok=True)
            for p in self.dir.glob("*.parquet"):
                m = _PART.match(p.name)
                if m and int(m.group(2)) > start:  # trained again from the checkpoint: written again
                    p.unlink()
            for p in self.dir.glob(".*.tmp"):
                p.unlink(missing_ok=True)
            if not resume or not (self.dir / "state-000000.parquet").exists():
                st = sampler.online
                write_parquet(
                    st.rows(0, cfg.run_id, range(len(st.states))),
                    self.dir / "state-000000.parquet",
                    ds.TRAIN_DIFFICULTY,
                )
        acc.wait_for_everyone()

    def step(self, step: int, batches) -> None:
        """Record 1-based ``step``'s freshly sampled groups and fold them into the online state."""
        st = self.sampler.online
        if not self.enabled:
            st.events.clear()
            st.changed.clear()
            return
        acc = self.acc
        first = acc.process_index * (self.cfg.prompts_per_step // acc.num_processes)
        table, groups = group_rows(batches, first, step, self.cfg.run_id, self.cfg)
        self._write(table, f"rollouts-{step:06d}-{acc.process_index:03d}.parquet")
        everyone = sorted(_gather(acc, [dataclasses.asdict(g) for g in groups]), key=lambda g: g["slot"])
        st.update(step, [Group(**g) for g in everyone])
        if acc.is_main_process:
            self._write(st.rows(step, self.cfg.run_id, sorted(st.changed)), f"state-{step:06d}.parquet")
            if st.events:
                ev = pa.Table.from_pylist(
                    [{"run_id": self.cfg.run_id, **e} for e in st.events], schema=ds.TRAIN_EVENTS
                )
                self._write(ev, f"events-{step:06d}.parquet")
        st.events.clear()
        st.changed.clear()
        if step % self.cfg.checkpoint_every == 0 or step == self.cfg.max_steps:
            self.sync()  # this step ends in a checkpoint

    def _write(self, table: pa.Table, name: str) -> None:
        path = self.dir / name
        tmp = path.with_name(f".{name}.tmp")
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
        self._unsynced.append(path)

    def sync(self) -> None:
        """fsync the parts written since the last call, and their folder."""
        for p in self._unsynced:
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        if self._unsynced:
            fd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        self._unsynced.clear()

    def fold(self, steps_done: int, config: str, log: Callable[[str], None]) -> bool:
        """Process 0: the parts into the workspace tables (one transaction). A locked database is
        noted, not fatal: the parts stay and the next fold (the next checkpoint, the end, a resume)
        takes them."""
        if not self.enabled:
            return False
        self.sync()  # a checkpoint off the checkpoint_every rule (--stop-at): its parts, now
        if not self.acc.is_main_process:
            return False
        try:
            fold(self.workspace, self.run_dir, self.cfg, steps_done, config)
        except CurateError as e:
            log(f"note: run record not folded into {self.workspace.db_path} yet: {e}")
            return False
        return True


def read_parts(run_dir: Path, upto: int | None = None) -> dict[str, pa.Table]:
    """The run's parts (steps <= ``upto``) as one table each: rollouts, state, events."""
    schemas = {"rollouts": ds.TRAIN_ROLLOUTS, "state": ds.TRAIN_DIFFICULTY, "events": ds.TRAIN_EVENTS}
    found: dict[str, list] = {k: [] for k in schemas}
    for p in sorted((Path(run_dir) / RECORD).glob("*.parquet")):
        m = _PART.match(p.name)
        if m and (upto is None or int(m.group(2)) <= upto):
            found[m.group(1)].append((int(m.group(2)), int(m.group(3) or 0), p))
    out = {}
    for kind, parts in found.items():
        tables = [read_parquet(p, schemas[kind]) for _, _, p in sorted(parts)]
        out[kind] = pa.concat_tables(tables) if tables else schemas[kind].empty_table()
    return out


def fold(ws: Workspace, run_dir: Path, cfg, steps_done: int, config: str) -> None:
    """Replace the run's rows of train_rollouts / train_difficulty / train_events / train_runs by
    its parts up to ``steps_done`` (later parts belong to a step not yet checkpointed)."""
    parts = read_parts(run_dir, steps_done)
    run = dict(
        run_id=cfg.run_id,
        curriculum=cfg.curriculum,
        model=cfg.model,
        max_steps=cfg.max_steps,
        group_size=cfg.group_size,
        steps_recorded=steps_done,
        folded_at=now(),
        config=config,
    )
    tables = {
        "train_rollouts": parts["rollouts"],
        "train_difficulty": parts["state"],
        "train_events": parts["events"],
        "train_runs": pa.Table.from_pylist([run], schema=ds.TRAIN_RUNS),
    }
    with ws.connect() as con:
        replace_rows(con, {"run_id": cfg.run_id}, tables)
