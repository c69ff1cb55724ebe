"""`curate score`: G stochastic answers per sample, each scored; per-sample difficulty.

Layout of a run (``workspace/scores/<run_id>/``):

    config.toml          the resolved config (core/config.py: every run kind keeps it so)
    run.json             the model fingerprint, prompt version, formulas
    selection.parquet    the exact sample ids of the run, fixed at its first start
    part-000042.parquet  rollouts of chunk 42 (``part_size`` samples), written atomically

Chunks are numbered over the whole selection and dealt round-robin to ranks (``RANK`` /
``WORLD_SIZE`` from torchrun or ``accelerate launch``), so a part's name does not depend on the
number of processes: a run resumed with another world size still finishes every chunk once. A part
exists only complete (temp file + rename); killing the job loses at most the chunks in flight.
When every part exists, one process (rank 0) folds them into the DuckDB tables ``rollouts``,
``scores``, ``score_skips`` and ``score_runs`` in one transaction (DuckDB has one writer).
Re-running a finished run does nothing, except for its skipped samples whose reason is gone (the
missing image now exists, the unreadable one now opens): those are scored, their parts rewritten
(atomically) and the run folded again, as a rerun of `make` rebuilds what failed.

The core, ``score_chunk``, is pure: rows + backend + config -> rollout rows.

Over 500 lines because one run's life (selection, parts, ranks, resume, fold, the skips it reports)
shares its run folder, config and error, and reads best in that order.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import data_schemas as ds
from core.config import config_dict, config_toml, load_config
from core.difficulty import DEFAULT as DEFAULT_DIFFICULTY
from core.difficulty import DifficultyWeights, formulas, get_difficulty, s_diff_frame
from core.errors import CurateError
from core.models.backend import synthetic_world_note
from core.models.budget import RULE as BUDGET_RULE
from core.models.budget import batch_budget
from core.models.protocol import GenConfig
from core.models.vllm_engine import ENGINES, load_engine
from core.rewards import score_answer
from core.samples import load_image, request_for, select_samples
from core.workspace import (
    Workspace,
    WorkspaceError,
    finished_score_run,
    now,
    read_parquet,
    replace_rows,
    write_file_atomic,
    write_parquet,
)
from curate.label_quality import FORMULA as LABEL_QUALITY_FORMULA
from curate.label_quality import label_quality_frame


class ScoreError(CurateError):
    """A scoring run that cannot start or finish (one line)."""


class ScoreInterrupted(KeyboardInterrupt):
    """Ctrl-C during scoring: ``kept`` of ``total`` samples are in durable parts (a rerun resumes)."""

    def __init__(self, run_id: str, kept: int, total: int):
        super().__init__(f"{kept}/{total} scored; rerun the same command to resume")
        self.run_id, self.kept, self.total = run_id, kept, total


@dataclass(frozen=True)
class ScoreConfig:
    model: str = "base"
    n_samples: int = 8
    temperature: float = 1.0
    top_p: float = 1.0
    seed: int = 0
    batch_size: int = 8
    max_new_tokens: int | None = None  # None: each batch's answer budget (core/models/budget.py)
    dataset: str | None = None
    split: str | None = None
    task: str | None = None
    limit: int | None = None
    run_id: str | None = None
    part_size: int = 64
    weights: DifficultyWeights = field(default_factory=DifficultyWeights)
    difficulty: str = DEFAULT_DIFFICULTY  # the S_diff function (core.difficulty.DIFFICULTIES)
    trust_remote_code: bool = False
    engine: str = "transformers"  # or "vllm" (core/models/vllm_engine.py)
    tensor_parallel_size: int = 1  # vllm: GPUs per model copy

    def __post_init__(self):
        get_difficulty(self.difficulty)  # an unknown name fails before any model loads
        if self.engine not in ENGINES:
            raise ValueError(f"--engine {self.engine!r}: choose {' or '.join(ENGINES)}")
        if self.tensor_parallel_size < 1 or (self.engine != "vllm" and self.tensor_parallel_size != 1):
            raise ValueError("--tensor-parallel-size takes a count >= 1, with --engine vllm")

    def run_key(self, fingerprint: str, prompt_version: str) -> dict[str, Any]:
        """What makes two runs the same run (the default run id hashes it)."""
        keep = (
            "n_samples",
            "temperature",
            "top_p",
            "seed",
            "max_new_tokens",
            "dataset",
            "split",
            "task",
            "limit",
            "difficulty",
        )
        # Engines draw different answers from one seed; the default engine keeps its run ids.
        engine = {} if self.engine == "transformers" else {"engine": self.engine}
        return {
            "fingerprint": fingerprint,
            "prompt_version": prompt_version,
            **{k: getattr(self, k) for k in keep},
            **engine,
        }


def default_run_id(cfg: ScoreConfig, fingerprint: str, prompt_version: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9]+", "-", Path(cfg.model.rstrip("/")).name).strip("-")[:40] or "model"
    h = hashlib.sha256(
        json.dumps(cfg.run_key(fingerprint, prompt_version), sort_keys=True).encode()
    ).hexdigest()
    return f"{slug}-g{cfg.n_samples}-{h[:10]}"


# ----------------------------------------------------------------------------------------------
# the pure core


def score_chunk(
    rows: Sequence[dict],
    backend,
    cfg: ScoreConfig,
    run_id: str,
    image_loader=load_image,
    on_batch: Callable[[int], None] | None = None,
) -> pa.Table:
    """Rollout rows (``ROLLOUTS`` schema) for a list of samples; skipped samples get one row with
    ``k = -1`` and the reason in ``skip_reason``. ``on_batch(n)``: after each batch of n samples."""
    out: list[dict] = []
    for start in range(0, len(rows), cfg.batch_size):
        batch, requests = [], []
        todo = rows[start : start + cfg.batch_size]
        for r in todo:
            reason = None
            if not (r["prompt_text"] or "").strip():
                reason = "empty_prompt"
            image = None
            if reason is None:
                image, reason = image_loader(r["image_path"])
            if reason is not None:
                out.append(_skip(run_id, r["sample_id"], reason))
                continue
            batch.append(r)
            requests.append(request_for(r, image))
        if not requests:
            if on_batch:
                on_batch(len(todo))
            continue
        gen = GenConfig(
            max_new_tokens=batch_budget(backend, requests, cfg.max_new_tokens),
            temperature=cfg.temperature,
            top_p=cfg.top_p,
            seed=cfg.seed,
        )
        groups = backend.sample(requests, cfg.n_samples, gen)
        for r, req, group in zip(batch, requests, groups, strict=True):
            for k, c in enumerate(group):
                s = score_answer(
                    c.text,
                    req.boxes,
                    req.width,
                    req.height,
                    to_pixels=backend.adapter.pixel_mapper(req.size, c.input_size),
                    category=r["category"],
                    prompt_text=r["prompt_text"],
                )
                mean_logprob = c.mean_logprob
                out.append(
                    dict(
                        run_id=run_id,
                        sample_id=r["sample_id"],
                        k=k,
                        text=c.text,
                        parsed_ok=s.ok,
                        boxes=s.boxes.tolist() if s.ok else [],
                        iou=float(s.iou),
                        mean_logprob=float(mean_logprob) if np.isfinite(mean_logprob) else None,
                        label_ok=s.label_ok,
                        n_tokens=len(c.token_ids),
                        fail_reason=None if s.ok else (s.reason or "unparsed"),
                        truncated=not c.finished,
                        skip_reason=None,
                    )
                )
        if on_batch:
            on_batch(len(todo))
    return pa.Table.from_pylist(out, schema=ds.ROLLOUT_PARTS)


def _skip(run_id: str, sample_id: str, reason: str) -> dict:
    return dict(
        run_id=run_id,
        sample_id=sample_id,
        k=-1,
        text="",
        parsed_ok=False,
        boxes=[],
        iou=0.0,
        mean_logprob=None,
        label_ok=False,
        n_tokens=0,
        fail_reason=None,
        truncated=None,
        skip_reason=reason,
    )


# ----------------------------------------------------------------------------------------------
# selection, parts, resume


@dataclass
class Run:
    ws: Workspace
    run_id: str

    @property
    def dir(self) -> Path:
        return self.ws.score_dir(self.run_id)

    def part(self, chunk: int) -> Path:
        return self.dir / f"part-{chunk:06d}.parquet"

    def done_chunks(self) -> set[int]:
        return {int(p.stem.split("-")[1]) for p in self.dir.glob("part-*.parquet")}


def select(ws: Workspace, cfg: ScoreConfig) -> pa.Table:
    with ws.connect(read_only=True) as con:
        t = select_samples(con, cfg.dataset, cfg.split, cfg.task)
    if cfg.limit is not None:
        t = t.slice(0, cfg.limit)
    if t.num_rows == 0:
        raise ScoreError(f"no samples match dataset={cfg.dataset} split={cfg.split} task={cfg.task}")
    return t


def _selection(run: Run, ws: Workspace, cfg: ScoreConfig, rank: int, wait) -> pa.Table:
    """The run's samples: fixed at first start, so a resumed run scores exactly the same set."""
    path = run.dir / "selection.parquet"
    if rank == 0 and not path.exists():
        write_parquet(select(ws, cfg), path, _SELECTION_SCHEMA)
    wait()
    sel = read_parquet(path, _SELECTION_SCHEMA)
    return sel


_SELECTION_SCHEMA = pa.schema(
    [
        pa.field("sample_id", pa.string(), False),
        pa.field("dataset", pa.string(), False),
        pa.field("split", pa.string(), False),
        pa.field("task", pa.string(), False),
        pa.field("prompt_text", pa.string(), False),
        pa.field("category", pa.string()),
        pa.field("boxes", ds.BOXES, False),
        pa.field("image_path", pa.string(), False),
        pa.field("width", pa.int32(), False),
        pa.field("height", pa.int32(), False),
    ],
    metadata={"table": "score_selection", "schema_version": str(ds.SCHEMA_VERSION)},
)


class RankLock:
    """One process per (run, rank): a second `curate score` on the same run refuses to start."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise ScoreError(
                f"run {self.path.parent.name} is already being scored by another process"
            ) from None
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


def dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def _barrier(world: int) -> Callable[[], None]:
    if world <= 1:
        return lambda: None
    from accelerate import PartialState

    state = PartialState(cpu=not _cuda())
    return state.wait_for_everyone


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@dataclass
class Outcome:
    run_id: str
    n_selected: int
    n_scored: int
    n_skipped: int
    already_finished: bool
    summary: dict[str, Any]


def run_score(
    ws: Workspace,
    cfg: ScoreConfig,
    backend=None,
    progress: Callable[[int, int], None] | None = None,
    on_start: Callable[[str, int, int, int], None] | None = None,
    note: Callable[[str], None] | None = None,
) -> Outcome:
    """Score (or resume) a run; fold it into DuckDB when complete. ``backend`` defaults to
    ``load_engine(cfg.engine, cfg.model)``; ``progress(n_done, n_to_do)`` is called after each
    generation batch, ``on_start(run_id, n_selected, n_this_rank, n_to_do)`` once the selection is
    known and ``note(line)`` for what the user should know before the scores (once a run). Ctrl-C
    raises ``ScoreInterrupted``, which says how many samples are kept."""
    if backend is None:
        backend = load_engine(
            cfg.engine,
            cfg.model,
            trust_remote_code=cfg.trust_remote_code,
            batch_size=cfg.batch_size,
            tensor_parallel_size=cfg.tensor_parallel_size,
        )
    rank, world = dist_env()
    wait = _barrier(world)
    run_id = cfg.run_id or default_run_id(cfg, backend.fingerprint, backend.prompt_version)
    run = Run(ws, run_id)
    finished = _finished_run(ws, run, cfg)
    if finished is not None:
        return finished
    started = now()
    with RankLock(run.dir / f".lock-rank{rank}"):
        meta = _write_meta(run, cfg, backend, started) if rank == 0 else None
        if meta is not None and meta["config"].get("engine", "transformers") != cfg.engine:
            raise ScoreError(
                f"run {run_id} was started with --engine {meta['config'].get('engine', 'transformers')}: "
                "resume it with that engine (answers differ between engines)"
            )
        sel = _selection(run, ws, cfg, rank, wait)
        rows = sel.to_pylist()
        chunks = _chunks(rows, cfg.part_size)
        mine = [c for c in range(len(chunks)) if c % world == rank]
        have = run.done_chunks()
        todo = {c: chunks[c] for c in mine if c not in have}
        todo |= _retryable(run, chunks, [c for c in mine if c in have])  # skips whose reason is gone
        n_mine, n_todo = sum(len(chunks[c]) for c in mine), sum(len(r) for r in todo.values())
        if on_start:
            on_start(run_id, len(rows), n_mine, n_todo)
        line = synthetic_world_note(
            cfg.model, zip(sel["width"].to_pylist(), sel["height"].to_pylist(), strict=True)
        )
        if note and line and n_todo:
            note(line)
        done = left = 0

        def batch_done(n: int) -> None:
            nonlocal done
            done += n
            if progress:
                progress(done, n_todo)

        try:
            for c, todo_rows in todo.items():
                part = score_chunk(todo_rows, backend, cfg, run_id, on_batch=batch_done)
                if c in have:  # a retry: the part keeps its other samples' rows
                    part = _merge_part(_read_part(run.part(c)), part)
                write_parquet(part, run.part(c), ds.ROLLOUT_PARTS)
                left += len(todo_rows)
        except KeyboardInterrupt:
            raise ScoreInterrupted(run_id, n_mine - n_todo + left, n_mine) from None
    wait()
    out = Outcome(run_id, len(rows), done, 0, False, {})
    if rank == 0:
        missing = sorted(set(range(len(chunks))) - run.done_chunks())
        if missing:
            raise ScoreError(
                f"run {run_id}: chunks {missing[:5]} missing after scoring (another rank failed?)"
            )
        out = fold(ws, run, meta or _read_meta(run), sel, cfg.weights, started, cfg.difficulty)
    # every rank returns once rank 0 has folded the run: a caller's next run then reads a database
    # no process is writing (DuckDB takes one writer, and no reader beside it)
    wait()
    return out


def _chunks(rows: list[dict], part_size: int) -> list[list[dict]]:
    return [rows[i : i + part_size] for i in range(0, len(rows), part_size)]


def _finished_run(ws: Workspace, run: Run, cfg: ScoreConfig) -> Outcome | None:
    """The outcome of a finished run with nothing left to retry, else None (score, or retry). Every
    rank looks at every chunk, so that all of them decide alike."""
    if not _finished(ws, run.run_id):
        return None
    with ws.connect(read_only=True) as con:
        n_scored = con.execute("SELECT n_scored FROM score_runs WHERE run_id = ?", [run.run_id]).fetchone()[0]
        skipped = dict(
            con.execute("SELECT sample_id, reason FROM score_skips WHERE run_id = ?", [run.run_id]).fetchall()
        )
    groups = []
    path = run.dir / "selection.parquet"
    if skipped and path.exists():
        rows = read_parquet(path, _SELECTION_SCHEMA).to_pylist()
        chunks = _chunks(rows, cfg.part_size)
        where = {r["sample_id"]: i // cfg.part_size for i, r in enumerate(rows)}
        retry = {where[s] for s, reason in skipped.items() if _image_reason(reason) and s in where}
        if _retryable(run, chunks, sorted(retry)):
            return None
        groups = skip_groups(
            [
                (r["sample_id"], skipped[r["sample_id"]], r["image_path"])
                for r in rows
                if r["sample_id"] in skipped
            ]
        )
    summary = {"samples": n_scored, "skipped": len(skipped), "skips": groups}
    return Outcome(run.run_id, n_scored + len(skipped), n_scored, len(skipped), True, summary)


def _image_reason(reason: str | None) -> bool:
    return bool(reason) and (reason == "missing_image" or reason.startswith("corrupt_image"))


def _retryable(run: Run, chunks: list[list[dict]], candidates: Sequence[int]) -> dict[int, list[dict]]:
    """Per written chunk of ``candidates``: its samples skipped for an image that now opens."""
    out = {}
    for c in candidates:
        try:
            part = pq.read_table(run.part(c), columns=["sample_id", "k", "skip_reason"]).to_pylist()
        except (pa.ArrowException, OSError):
            continue  # an unreadable part: the fold names it
        gone = {r["sample_id"] for r in part if r["k"] < 0 and _image_reason(r["skip_reason"])}
        rows = [r for r in chunks[c] if r["sample_id"] in gone and load_image(r["image_path"])[1] is None]
        if rows:
            out[c] = rows
    return out


def _merge_part(old: pa.Table, new: pa.Table) -> pa.Table:
    """``old`` with the rows of ``new``'s samples replaced by ``new``'s."""
    redone = pa.array(sorted(set(new.column("sample_id").to_pylist())))
    kept = old.filter(pc.invert(pc.is_in(old.column("sample_id"), value_set=redone)))
    return pa.concat_tables([kept, new])


def _write_meta(run: Run, cfg: ScoreConfig, backend, started) -> dict:
    """The run's record at its first start: config.toml (the resolved config, as every run keeps
    it), then run.json (what else makes the run: the model's fingerprint, the prompt version, the
    formulas). A run that has them is resumed from them."""
    path = run.dir / "run.json"
    if path.exists():
        return _read_meta(run)
    write_file_atomic(run.dir / "config.toml", config_toml(cfg, "resolved `curate score` config"))
    meta = dict(
        run_id=run.run_id,
        model=cfg.model,
        model_fingerprint=backend.fingerprint,
        prompt_version=backend.prompt_version,
        started_at=started.isoformat(),
        formulas={**formulas(cfg.difficulty, cfg.weights), "token_budget": cfg.max_new_tokens or BUDGET_RULE},
    )
    write_file_atomic(path, json.dumps(meta, indent=2, sort_keys=True, default=str))
    return {**meta, "config": config_dict(cfg)}


def _read_meta(run: Run) -> dict:
    """run.json, with the run's config (``meta["config"]``) from its config.toml, or from run.json
    itself for a run started before config.toml was kept."""
    path = run.dir / "run.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ScoreError(
            f"{path}: unreadable run record ({e}); delete the run folder to start over"
        ) from None
    if "config" in meta:
        return meta
    path = run.dir / "config.toml"
    try:
        return {**meta, "config": config_dict(load_config(ScoreConfig, path))}
    except ValueError as e:
        raise ScoreError(
            f"{path}: unreadable run config ({e}); delete the run folder to start over"
        ) from None


def _finished(ws: Workspace, run_id: str) -> bool:
    if not ws.db_path.exists():
        return False
    with ws.connect(read_only=True) as con:
        return finished_score_run(con, run_id) is not None


# ----------------------------------------------------------------------------------------------
# fold


def fold(
    ws: Workspace,
    run: Run,
    meta: dict,
    sel: pa.Table,
    weights: DifficultyWeights,
    started,
    difficulty: str = DEFAULT_DIFFICULTY,
) -> Outcome:
    """All parts -> rollouts / scores / score_skips / score_runs in DuckDB (one transaction).
    S_diff is the run's own difficulty function (run.json's formulas), else ``difficulty``."""
    difficulty = meta.get("formulas", {}).get("difficulty", difficulty)
    parts = []
    for p in sorted(run.dir.glob("part-*.parquet")):
        try:
            parts.append(pl.from_arrow(_read_part(p)))
        except WorkspaceError as e:
            raise ScoreError(f"{e} (delete it and re-run to rescore that chunk)") from None
    allrows = pl.concat(parts) if parts else pl.from_arrow(ds.ROLLOUT_PARTS.empty_table())
    skips = allrows.filter(pl.col("k") < 0)
    rollouts = allrows.filter(pl.col("k") >= 0)
    seen = set(allrows["sample_id"].unique().to_list())
    selected = set(sel.column("sample_id").to_pylist())
    if seen != selected or rollouts.select(pl.struct("sample_id", "k").is_duplicated().any()).item():
        raise ScoreError(
            f"run {run.run_id}: parts cover {len(seen)} samples, selection has {len(selected)} (or duplicates)"
        )
    annotations = pl.from_arrow(sel.select(["sample_id", "boxes"]))
    scores = (
        s_diff_frame(rollouts, weights, difficulty)
        .join(label_quality_frame(rollouts, annotations), on="sample_id", how="left")
        .with_columns(pl.lit(run.run_id).alias("run_id"))
    )
    finished = now()
    run_row = dict(
        run_id=run.run_id,
        model=meta["model"],
        model_fingerprint=meta["model_fingerprint"],
        prompt_version=meta["prompt_version"],
        n_samples=int(meta["config"]["n_samples"]),
        temperature=float(meta["config"]["temperature"]),
        top_p=float(meta["config"]["top_p"]),
        seed=int(meta["config"]["seed"]),
        started_at=_parse_ts(meta.get("started_at")) or started,
        finished_at=finished,
        n_scored=scores.height,
        formulas=json.dumps({**meta["formulas"], "label_quality": LABEL_QUALITY_FORMULA}, sort_keys=True),
        difficulty=difficulty,
        truncated_share=rollouts["truncated"].cast(pl.Float64).mean(),  # None: parts from before it was kept
    )
    tables = {
        "rollouts": ds.conform(rollouts.to_arrow(), ds.ROLLOUTS),
        "scores": ds.conform(scores.to_arrow(), ds.SCORES),
        "score_skips": ds.conform(
            skips.select("run_id", "sample_id", pl.col("skip_reason").alias("reason")).to_arrow(),
            ds.SCORE_SKIPS,
        ),
        "score_runs": pa.Table.from_pylist([run_row], schema=ds.SCORE_RUNS),
    }
    with ws.connect() as con:
        replace_rows(con, {"run_id": run.run_id}, tables)
    paths = dict(zip(sel.column("sample_id").to_pylist(), sel.column("image_path").to_pylist(), strict=True))
    groups = skip_groups(
        [(sid, why, paths[sid]) for sid, why in skips.select("sample_id", "skip_reason").iter_rows()]
    )
    return Outcome(
        run.run_id, len(selected), scores.height, skips.height, False, _summary(rollouts, scores, groups)
    )


def _read_part(path: Path) -> pa.Table:
    """A part; one written before rollouts kept ``truncated`` reads with it null."""
    try:
        names = pq.read_schema(path).names
    except (pa.ArrowException, OSError) as e:
        raise WorkspaceError(f"{path}: unreadable rollout part: {e}") from None
    if "truncated" in names:
        return read_parquet(path, ds.ROLLOUT_PARTS)
    t = pq.read_table(path)
    return ds.conform(t.append_column("truncated", pa.nulls(t.num_rows, pa.bool_())), ds.ROLLOUT_PARTS)


def _parse_ts(s):
    return datetime.fromisoformat(s) if s else None


def _summary(rollouts: pl.DataFrame, scores: pl.DataFrame, skips: list[dict]) -> dict[str, Any]:
    out = {"samples": scores.height, "skipped": sum(g["n"] for g in skips), "skips": skips}
    if scores.height == 0:
        return out
    hist, edges = np.histogram(scores["s_diff"].to_numpy(), bins=10, range=(0.0, 1.0))
    return {
        **out,
        "rollouts": rollouts.height,
        "format_rate": float(rollouts["parsed_ok"].mean()),
        "iou_mean": float(scores["iou_mean"].mean()),
        "iou_var_mean": float(scores["iou_var"].mean()),
        "truncated_share": rollouts["truncated"].cast(pl.Float64).mean(),
        "s_diff_hist": [(float(edges[i]), int(hist[i])) for i in range(len(hist))],
    }


# ----------------------------------------------------------------------------------------------
# what was skipped, and what to do about it


def skip_groups(skips: Sequence[tuple[str, str, str]]) -> list[dict]:
    """(sample_id, reason, image_path) of skipped samples -> per reason: the count, a first example
    (the image for an image reason, else the sample) and the number of distinct ones, most first."""
    seen: dict[str, list[str]] = {}
    for sid, reason, path in sorted(skips):
        seen.setdefault(reason, []).append(path if _image_reason(reason) else sid)
    groups = [
        {"reason": r, "n": len(ex), "example": ex[0], "n_examples": len(set(ex))} for r, ex in seen.items()
    ]
    return sorted(groups, key=lambda g: (-g["n"], g["reason"]))


def skip_line(g: dict) -> str:
    """One line: how many samples were skipped, why (with an example) and the fix."""
    n, reason, example = g["n"], g["reason"], g["example"]
    more = f", and {g['n_examples'] - 1} more" if g["n_examples"] > 1 else ""
    head = f"{n} sample{'s' if n != 1 else ''} skipped"
    if reason == "missing_image":
        return (
            f"{head}: image file missing ({example}{more}); add the images there and rerun "
            "the same command to score them"
        )
    if reason.startswith("corrupt_image"):
        why = reason.partition(":")[2].strip() or "unreadable"
        return (
            f"{head}: image file unreadable ({example}{more}: {why}); replace the files and "
            "rerun the same command to score them"
        )
    if reason == "empty_prompt":
        return (
            f"{head}: empty prompt ({example}{more}); fix the expressions in the source, "
            "convert again and score under a new --run-id"
        )
    return f"{head}: {reason} ({example}{more})"
