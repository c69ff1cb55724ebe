"""Storage faults: a read-only workspace, a full disk, corrupted files. Clear one-line messages, and
nothing half-written left visible (the old files stay byte for byte, no temp files remain)."""

from __future__ import annotations

import ctypes
import errno
import hashlib
import os
import resource
import signal
import stat
import subprocess
from pathlib import Path

import pytest

import core.workspace as workspace_mod
from core.models.fake import FakeBackend
from curate.score import Run, ScoreConfig, run_score

from .helpers import BIN, REPO, assert_one_line_error, curate, db, entries, entry_args, python_env, train


def snapshot(root: Path) -> dict[str, str]:
    """Every file under ``root`` (temp files included) and its hash."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.endswith(".wal")
    }


@pytest.fixture
def converted(data, tmp_path) -> tuple[Path, dict]:
    """A workspace holding CODA, converted once cleanly."""
    e = entries(data)["coda"]
    ws = tmp_path / "ws"
    res = curate("convert", *entry_args(e), "-w", ws)
    assert res.exit_code == 0, res.output
    return ws, e


def cli_result(proc: subprocess.CompletedProcess):
    """A subprocess result in the shape ``assert_one_line_error`` reads."""
    proc.output = (proc.stdout or "") + (proc.stderr or "")
    proc.exit_code = proc.returncode
    proc.exception = None
    return proc


# ----------------------------------------------------------------------------------------------
# read-only workspace: a real permission failure, in a process that cannot override it


def _drop_dac_override():
    # root ignores file modes; without CAP_DAC_OVERRIDE / CAP_DAC_READ_SEARCH it obeys them
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2):
        libc.prctl(24, cap, 0, 0, 0)  # PR_CAPBSET_DROP: gone from this process's children on exec


def run_restricted(*args: str) -> subprocess.CompletedProcess:
    exe, *rest = args
    return subprocess.run(
        [str(BIN / exe), *map(str, rest)],
        capture_output=True,
        text=True,
        timeout=120,
        env=python_env(),
        cwd=REPO,
        preexec_fn=_drop_dac_override if os.geteuid() == 0 else None,
    )


def make_read_only(root: Path) -> None:
    for p in [root, *root.rglob("*")]:
        mode = p.stat().st_mode
        p.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


@pytest.fixture
def read_only(converted):
    ws, e = converted
    make_read_only(ws)
    probe = run_restricted("python", "-c", f"open({str(ws / 'probe')!r}, 'w')")
    if probe.returncode == 0:
        pytest.skip("this environment can write to read-only folders")
    yield ws, e
    for p in [ws, *ws.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)


@pytest.mark.slow
def test_read_only_workspace(read_only):
    ws, e = read_only
    before = snapshot(ws)
    res = cli_result(run_restricted("curate", "convert", *entry_args(e), "-w", ws))
    assert_one_line_error(res, str(ws), "Permission denied")
    res = cli_result(run_restricted("curate", "score", "--model", "fake", "--samples", "2", "-w", ws))
    assert_one_line_error(res, str(ws), "Permission denied")
    assert snapshot(ws) == before
    ok = run_restricted("curate", "sql", "SELECT count(*) AS n FROM images", "-w", ws, "--format", "json")
    assert ok.returncode == 0 and '"n":' in ok.stdout, ok.stderr  # reading still works


# ----------------------------------------------------------------------------------------------
# full disk, injected: the Parquet writer runs out of space half way through a file


@pytest.fixture
def disk_full_after(monkeypatch):
    """``arm(n)``: the n-th and later Parquet writes stop half way with ENOSPC."""
    real = workspace_mod.pq.write_table
    state = {"left": None, "hits": 0}

    def write_table(table, where, **kw):
        if state["left"] is not None:
            state["left"] -= 1
            if state["left"] < 0:
                state["hits"] += 1
                import io

                buf = io.BytesIO()
                real(table, buf, **kw)
                where.write(buf.getvalue()[: len(buf.getvalue()) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(table, where, **kw)

    monkeypatch.setattr(workspace_mod.pq, "write_table", write_table)

    def arm(n: int):
        state["left"] = n
        return state

    return arm


@pytest.mark.parametrize("after", [0, 2, 4])
def test_disk_full_during_convert_keeps_the_old_tables(converted, disk_full_after, after):
    ws, e = converted
    before = snapshot(ws)
    counts = db(ws, "SELECT count(*) FROM objects")
    state = disk_full_after(after)  # the 1st, 3rd or 5th of the five tables
    res = curate("convert", *entry_args(e), "-w", ws)
    assert state["hits"] == 1
    assert_one_line_error(res, "No space left on device", "coda")
    assert snapshot(ws) == before  # no temp file, no half table, DuckDB untouched
    assert db(ws, "SELECT count(*) FROM objects") == counts


def test_disk_full_while_scoring_leaves_only_whole_parts_and_resumes(
    fresh_workspace, sample_workspace, disk_full_after, tmp_path
):
    from .test_crashes import copy_ws, scored

    ws = fresh_workspace
    args = [
        "score",
        "--model",
        "fake",
        "--samples",
        "4",
        "--part-size",
        "16",
        "--dataset",
        "coda",
        "--run-id",
        "full",
        "-w",
        ws.root,
    ]
    disk_full_after(4)  # selection.parquet and three parts fit, the fourth part does not
    assert_one_line_error(curate(*args), "No space left on device", "part-000003")
    run = Run(ws, "full")
    assert sorted(run.done_chunks()) == [0, 1, 2]
    assert [p.name for p in run.dir.iterdir() if p.name.startswith(".part")] == []  # no half part
    disk_full_after(10**9)  # room again: the same command resumes
    res = curate(*args)
    assert res.exit_code == 0, res.output
    clean = copy_ws(sample_workspace, tmp_path / "clean")
    run_score(
        clean,
        ScoreConfig(model="fake", n_samples=4, part_size=16, dataset="coda", run_id="full"),
        backend=FakeBackend(),
    )
    assert scored(ws.root, "full") == scored(clean.root, "full")


# ----------------------------------------------------------------------------------------------
# full disk, real: the kernel refuses to grow any file past RLIMIT_FSIZE


def _limit_file_size(limit: int):
    def go():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a killed process
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return go


@pytest.mark.slow
@pytest.mark.parametrize("limit", [2_000, 12_000])
def test_file_size_limit_during_convert_is_one_line_and_leaves_nothing_half_written(data, tmp_path, limit):
    e = entries(data)["coda"]
    ws = tmp_path / "ws"
    proc = subprocess.run(
        [str(BIN / "curate"), "convert", *entry_args(e), "-w", str(ws)],
        capture_output=True,
        text=True,
        timeout=120,
        env=python_env(),
        cwd=REPO,
        preexec_fn=_limit_file_size(limit),
    )
    assert_one_line_error(cli_result(proc), "File too large")
    leftovers = [p for p in ws.rglob("*") if p.is_file() and p.name.startswith(".")]
    assert leftovers == []
    res = curate("convert", *entry_args(e), "-w", ws)  # with room again, the same command works
    assert res.exit_code == 0, res.output


# ----------------------------------------------------------------------------------------------
# corrupted files


def _garble(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)] + b"\x00garbage" * 100)


def test_corrupted_score_part_is_named_and_the_run_recovers(fresh_workspace):
    ws = fresh_workspace
    args = [
        "score",
        "--model",
        "fake",
        "--samples",
        "2",
        "--part-size",
        "32",
        "--dataset",
        "coda",
        "--run-id",
        "c",
        "-w",
        ws.root,
    ]
    cfg = ScoreConfig(model="fake", n_samples=2, part_size=32, dataset="coda", run_id="c")

    class Stop(Exception):
        pass

    class Stopping(FakeBackend):
        calls = 0

        def sample(self, requests, n_samples, gen):
            Stopping.calls += 1
            if Stopping.calls > 8:
                raise Stop
            return super().sample(requests, n_samples, gen)

    with pytest.raises(Stop):
        run_score(ws, cfg, backend=Stopping())
    part = Run(ws, "c").part(0)
    _garble(part)
    res = curate(*args)
    assert_one_line_error(res, "part-000000.parquet", "delete it and re-run")
    part.unlink()
    res = curate(*args)
    assert res.exit_code == 0, res.output
    (n,) = db(ws.root, "SELECT count(*) FROM samples WHERE dataset = 'coda'")[0]
    assert db(ws.root, "SELECT count(DISTINCT sample_id) FROM scores WHERE run_id = 'c'") == [(n,)]


def test_corrupted_run_files_are_named(fresh_workspace):
    ws = fresh_workspace
    args = [
        "score",
        "--model",
        "fake",
        "--samples",
        "2",
        "--dataset",
        "cctsdb",
        "--run-id",
        "m",
        "-w",
        ws.root,
    ]
    cfg = ScoreConfig(model="fake", n_samples=2, dataset="cctsdb", run_id="m")

    class Stop(Exception):
        pass

    class Never(FakeBackend):
        def sample(self, requests, n_samples, gen):
            raise Stop

    with pytest.raises(Stop):
        run_score(ws, cfg, backend=Never())
    run = Run(ws, "m")
    _garble(run.dir / "selection.parquet")
    assert_one_line_error(curate(*args), "selection.parquet")
    (run.dir / "selection.parquet").unlink()
    (run.dir / "run.json").write_text('{"run_id": "m", "conf')
    assert_one_line_error(curate(*args), "run.json")


def test_corrupted_dataset_table_is_named(converted):
    ws, e = converted
    _garble(ws / "parquet" / "coda" / "images.parquet")
    assert_one_line_error(curate("convert", *entry_args(e), "-w", ws), "images.parquet")


def _zero_header(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(bytes(8192) + data[8192:])


def _garbage(path: Path) -> None:
    path.write_bytes(b"not a database " * 1000)


@pytest.mark.parametrize("damage", [_garbage, _zero_header], ids=["garbage", "zeroed header"])
def test_corrupted_database_is_one_line(converted, damage):
    ws, e = converted
    (ws / "curate.duckdb.wal").unlink(missing_ok=True)
    damage(ws / "curate.duckdb")
    assert_one_line_error(curate("sql", "SELECT count(*) FROM objects", "-w", ws), "curate.duckdb")
    before = snapshot(ws)
    assert_one_line_error(curate("convert", *entry_args(e), "-w", ws), "curate.duckdb")
    assert snapshot(ws) == before  # the parquet files were not replaced either


def test_corrupted_manifest_is_one_line(tmp_path):
    m = tmp_path / "stage1.parquet"
    m.write_bytes(b"PAR1" + os.urandom(64) + b"PAR1")
    res = train("run", "--manifest", m, "-w", tmp_path / "ws", "--no-progress", "--max-steps", "1")
    assert_one_line_error(res, "stage1.parquet", "not a readable Parquet manifest")
