"""Crashes: kill -9 the scorer and the trainer, resume, and get what an uninterrupted run gets.

Also: an exception mid-run (power cut in the backend), two scorers started on the same run, and a
checkpoint folder left half-renamed by a kill.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import data_schemas as ds
from core.models.fake import FakeBackend
from core.workspace import Workspace
from curate.score import RankLock, Run, ScoreConfig, ScoreError, run_score
from train.checkpoint import STATE, checkpoints
from train.data import from_workspace

from .helpers import BIN, REPO, db, python_env, read_json_lines

SEED = 20240611  # the kill points are random, and reproducible


def scored(ws: Path, run_id: str) -> dict[str, list]:
    """Every table a score run writes, without timestamps, sorted: what must match exactly."""
    q = {
        "scores": "SELECT * EXCLUDE (run_id) FROM scores WHERE run_id = ?",
        "rollouts": "SELECT * EXCLUDE (run_id) FROM rollouts WHERE run_id = ?",
        "skips": "SELECT * EXCLUDE (run_id) FROM score_skips WHERE run_id = ?",
        "runs": "SELECT n_samples, n_scored, model_fingerprint FROM score_runs WHERE run_id = ?",
    }
    return {k: sorted(db(ws, sql, [run_id]), key=str) for k, sql in q.items()}


def copy_ws(src: Workspace, dst: Path) -> Workspace:
    dst.mkdir()
    shutil.copy2(src.db_path, dst / "curate.duckdb")
    return Workspace(dst)


def start(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=python_env(),
        cwd=REPO,
    )


def kill9(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.communicate()


# ----------------------------------------------------------------------------------------------
# the scorer

SCORE = [
    "score",
    "--model",
    "fake",
    "--samples",
    "8",
    "--part-size",
    "8",
    "--batch-size",
    "1",
    "--dataset",
    "bdd100k",
    "--run-id",
    "k",
]
SCORE_CFG = ScoreConfig(model="fake", n_samples=8, part_size=8, batch_size=1, dataset="bdd100k", run_id="k")


@pytest.fixture
def reference(sample_workspace, tmp_path) -> dict[str, list]:
    """The uninterrupted run's tables."""
    ws = copy_ws(sample_workspace, tmp_path / "reference")
    run_score(ws, SCORE_CFG, backend=FakeBackend())
    return scored(ws.root, "k")


@pytest.mark.slow
def test_kill_9_at_five_random_points_then_resume_equals_an_uninterrupted_run(fresh_workspace, reference):
    ws = fresh_workspace
    cmd = [str(BIN / "curate"), *SCORE, "-w", str(ws.root)]
    run, rng = Run(ws, "k"), random.Random(SEED)
    n_chunks = -(-db(ws.root, "SELECT count(*) FROM samples WHERE dataset = 'bdd100k'")[0][0] // 8)
    points = []
    for i in range(5):
        before = len(run.done_chunks()) if run.dir.exists() else 0
        proc = start(cmd)
        deadline = time.time() + 120
        if i < 4:  # somewhere in the scoring loop: after a new part, a random while later
            while len(run.done_chunks()) <= before and proc.poll() is None and time.time() < deadline:
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, 0.25))
        else:  # every part written: the fold into DuckDB is running (or about to)
            while len(run.done_chunks()) < n_chunks and proc.poll() is None and time.time() < deadline:
                time.sleep(0.002)
        finished = proc.poll() is not None
        kill9(proc)
        points.append((len(run.done_chunks()), finished))
    assert sum(not f for _, f in points) >= 4, points  # the kills landed mid-run
    res = subprocess.run(cmd, capture_output=True, text=True, env=python_env(), cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stderr
    assert scored(ws.root, "k") == reference
    (n,) = db(ws.root, "SELECT count(*) FROM samples WHERE dataset = 'bdd100k'")[0]
    assert db(ws.root, "SELECT count(*), count(DISTINCT sample_id) FROM scores WHERE run_id = 'k'") == [
        (n, n)
    ]
    assert db(
        ws.root, "SELECT count(*), count(DISTINCT (sample_id, k)) FROM rollouts WHERE run_id = 'k'"
    ) == [(8 * n, 8 * n)]
    assert len(list(run.dir.glob("part-*.parquet"))) == n_chunks


@pytest.mark.slow
def test_a_second_scorer_on_the_same_run_is_refused_and_the_first_finishes(fresh_workspace, reference):
    ws = fresh_workspace
    cmd = [str(BIN / "curate"), *SCORE, "-w", str(ws.root)]
    first = start(cmd)
    run = Run(ws, "k")
    deadline = time.time() + 60
    while len(run.done_chunks()) < 2 and first.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    # paused mid-run (its lock held) while the second starts: the second's start-up can outlast
    # the first's remaining work on a busy machine, which would make this a race
    os.killpg(first.pid, signal.SIGSTOP)
    try:
        assert first.poll() is None, "the first scorer ended before the second started"
        second = subprocess.run(cmd, capture_output=True, text=True, env=python_env(), cwd=REPO, timeout=120)
    finally:
        os.killpg(first.pid, signal.SIGCONT)
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert second.returncode == 1
    assert second.stderr.strip().startswith("error:") and "\n" not in second.stderr.strip()
    assert "already being scored by another process" in second.stderr and "Traceback" not in second.stderr
    assert scored(ws.root, "k") == reference


class Crash(RuntimeError):
    pass


class CrashingBackend(FakeBackend):
    def __init__(self, after: int):
        super().__init__()
        self.calls, self.after = 0, after

    def sample(self, requests, n_samples, gen):
        self.calls += 1
        if self.calls > self.after:
            raise Crash("power cut")
        return super().sample(requests, n_samples, gen)


def test_resume_after_an_exception_equals_an_uninterrupted_run(fresh_workspace, sample_workspace, tmp_path):
    # (moved from tests/test_score.py)
    cfg = ScoreConfig(model="fake", n_samples=4, dataset="coda", part_size=16, batch_size=4, run_id="r")
    with pytest.raises(Crash):
        run_score(fresh_workspace, cfg, backend=CrashingBackend(after=9))
    run = Run(fresh_workspace, "r")
    assert 0 < len(run.done_chunks()) < 20  # some parts are durable, the run is not finished
    assert db(fresh_workspace.root, "SELECT count(*) FROM score_runs WHERE run_id = 'r'") == [(0,)]
    run_score(fresh_workspace, cfg, backend=FakeBackend())
    ref = copy_ws(sample_workspace, tmp_path / "clean")
    run_score(ref, cfg, backend=FakeBackend())
    assert scored(fresh_workspace.root, "r") == scored(ref.root, "r")


def test_rank_lock_refuses_a_second_holder(tmp_path):
    # (moved from tests/test_score.py) the lock itself, held by another process
    lock = tmp_path / "run" / ".lock-rank0"
    code = (
        "import sys, time; from pathlib import Path; from curate.score import RankLock\n"
        f"with RankLock(Path({str(lock)!r})):\n    print('held', flush=True); time.sleep(30)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ScoreError, match="already being scored"):
            with RankLock(lock):
                pass
    finally:
        holder.kill()
        holder.wait()
    with RankLock(lock):  # a dead holder's lock is free again (flock dies with the process)
        pass


# ----------------------------------------------------------------------------------------------
# the trainer

TIME_KEYS = ("samples_per_s", "rollout_s", "update_s", "time_s")


def without_time(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def train_cmd(ws: Path, manifest: Path, run_id: str, *extra: str) -> list[str]:
    return [
        str(BIN / "train"),
        "run",
        "--manifest",
        str(manifest),
        "--model",
        "tiny",
        "-w",
        str(ws),
        "--run-id",
        run_id,
        "--max-steps",
        "5",
        "--batch-size",
        "8",
        "--micro-batch-size",
        "4",
        "--group-size",
        "4",
        "--max-new-tokens",
        "16",
        "--lr",
        "1e-4",
        "--checkpoint-every",
        "1",
        "--num-iterations",
        "2",
        "--no-progress",
        *extra,
    ]


@pytest.fixture(scope="module")
def refcoco_manifest(sample_workspace, tmp_path_factory) -> Path:
    rows = from_workspace(sample_workspace, "refcoco", "train")[:8]
    path = tmp_path_factory.mktemp("manifest") / "m.parquet"
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST), path)
    return path


@pytest.mark.slow
def test_kill_9_the_trainer_then_resume_continues_the_metrics_exactly(refcoco_manifest, tmp_path):
    ws = tmp_path / "ws"
    whole = subprocess.run(
        train_cmd(ws, refcoco_manifest, "whole"),
        capture_output=True,
        text=True,
        env=python_env(),
        cwd=REPO,
        timeout=300,
    )
    assert whole.returncode == 0, whole.stderr[-2000:]
    proc = start(train_cmd(ws, refcoco_manifest, "cut"))
    ckpt = ws / "runs" / "cut" / "checkpoints"
    deadline = time.time() + 240
    while not (ckpt / "step-000002" / "trainer_state.json").is_file() and time.time() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.01)
    time.sleep(random.Random(SEED).uniform(0.0, 0.5))  # mid-step 3 (its rollout, loss or save)
    kill9(proc)
    steps = [r["step"] for r in read_json_lines(ws / "runs" / "cut" / "metrics.jsonl")]
    assert 2 <= len(steps) < 5, steps
    res = subprocess.run(
        train_cmd(ws, refcoco_manifest, "cut", "--resume"),
        capture_output=True,
        text=True,
        env=python_env(),
        cwd=REPO,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resumed cut from step-00000" in res.stdout
    a = read_json_lines(ws / "runs" / "whole" / "metrics.jsonl")
    b = read_json_lines(ws / "runs" / "cut" / "metrics.jsonl")
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5]  # none missing, none twice
    assert without_time(a) == without_time(b)


def test_a_checkpoint_folder_left_mid_rename_is_ignored(tmp_path):
    root = tmp_path / "run" / "checkpoints"
    for name in ("step-000002", "step-000003.tmp", "step-000004"):
        (root / name).mkdir(parents=True)
        (root / name / STATE).write_text(json.dumps({"step": int(name[5:11])}))
    (root / "step-000004" / STATE).unlink()  # killed before its state file: incomplete
    assert [p.name for p in checkpoints(tmp_path / "run")] == ["step-000002"]
