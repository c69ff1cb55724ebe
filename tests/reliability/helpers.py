"""Helpers of the reliability suite: the real CLIs, and the checks that every failure is one line
and every conversion accounts for its records."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import duckdb
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[2]
BIN = REPO / ".venv" / "bin"
SIZES = dict(refer=6, coda=4, bdd_train=5, bdd_val=3, cctsdb=4)  # seconds matter: ~1 MB in all

runner = CliRunner()


def curate(*args: str):
    from curate.cli import app

    return runner.invoke(app, [str(a) for a in args])


def train(*args: str):
    from train.cli import app

    return runner.invoke(app, [str(a) for a in args])


def assert_one_line_error(res, *needles: str) -> str:
    """Exit code non-zero, no traceback, and the error is exactly one line ``error: ...`` holding
    every needle (progress printed on stdout before it is allowed; stderr is that one line)."""
    out = res.output.strip()
    assert res.exit_code != 0, out
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert "Traceback" not in out, out
    err = (res.stderr or "").strip() if res.stderr is not None else out
    assert err.startswith("error:") and "\n" not in err, err
    for n in needles:
        assert n in err, f"{n!r} not in {err!r}"
    return err


def entry_args(entry: dict) -> list[str]:
    """``curate convert`` arguments for one ``pipelines.synth.entries`` value."""
    args = [entry["dataset"]]
    for key, flag in (("root", "--root"), ("ann", "--ann"), ("images", "--images")):
        if entry.get(key) is not None:
            args += [flag, str(entry[key])]
    for key, flag in (("split_by", "--split-by"), ("split", "--split")):
        if entry.get(key) is not None:
            args += [flag, entry[key]]
    return args


def entries(root: Path) -> dict[str, dict]:
    from pipelines import synth

    return synth.entries(root)


def db(ws: Path, sql: str, params=None) -> list[tuple]:
    con = duckdb.connect(str(Path(ws) / "curate.duckdb"), read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()


def convert_counts(ws: Path, dataset: str) -> dict[str, tuple[int, int, int]]:
    """kind -> (in, out, rejected) of the dataset's latest conversion, checked in = out + rejected
    and against the rows the tables really hold."""
    rows = db(  # convert_runs is a history: the latest run of the dataset is the current one
        ws,
        "SELECT kind, n_in, n_out, n_rejected FROM convert_runs WHERE dataset = ? "
        "AND started_at = (SELECT max(started_at) FROM convert_runs WHERE dataset = ?)",
        [dataset, dataset],
    )
    out = {}
    for kind, n_in, n_out, n_rej in rows:
        assert n_in == n_out + n_rej, (kind, n_in, n_out, n_rej)
        (stored,) = db(ws, "SELECT count(*) FROM rejects WHERE dataset = ? AND kind = ?", [dataset, kind])[0]
        assert stored == n_rej, (kind, stored, n_rej)
        out[kind] = (n_in, n_out, n_rej)
    for kind, table in (("image", "images"), ("object", "objects")):
        if kind in out:
            (n,) = db(ws, f"SELECT count(*) FROM {table} WHERE dataset = ?", [dataset])[0]
            assert n == out[kind][1], (kind, n, out[kind])
    return out


def python_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def run_cli(*args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """A CLI in its own process (``curate`` or ``train``), as a user runs it."""
    exe, *rest = args
    return subprocess.run(
        [str(BIN / exe), *map(str, rest)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=python_env(),
        cwd=REPO,
        **kw,
    )


def read_json_lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
