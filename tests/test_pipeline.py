"""`make curate` end to end on the embedded sample data: every format converts, reruns change nothing."""

from __future__ import annotations

import os
import shutil

import duckdb
import pytest
from rich.console import Console

from core.workspace import Workspace
from pipelines import curation

pytestmark = pytest.mark.slow  # the whole pipeline, twice: make test runs it, make test-fast does not

DATASETS = {"refcoco", "refcoco+", "refcocog", "coda", "bdd100k", "cctsdb", "vlmr1-jsonl", "lmms-parquet"}


def snapshot(ws: Workspace) -> dict:
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        return {
            t: con.execute(
                f"SELECT * EXCLUDE ({'image_root' if t == 'images' else 'dataset'}) FROM {t} ORDER BY ALL"
            ).fetchall()
            for t in ("images", "objects", "samples", "rejects")
        }
    finally:
        con.close()


@pytest.fixture(scope="module")
def sample_ws(tmp_path_factory):
    ws = Workspace(tmp_path_factory.mktemp("ws"))
    curation.run(ws, None, Console(file=open(os.devnull, "w")), model="fake")
    return ws


def test_every_dataset_lands_with_balanced_counts(sample_ws):
    con = duckdb.connect(str(sample_ws.db_path), read_only=True)
    got = {r[0] for r in con.execute("SELECT DISTINCT dataset FROM samples").fetchall()}
    assert got == DATASETS
    for ds_, kind, n_in, n_out, n_rej in con.execute(
        "SELECT dataset, kind, n_in, n_out, n_rejected FROM convert_runs"
    ).fetchall():
        assert n_in == n_out + n_rej, (ds_, kind)
    # both detection tasks exist for the driving datasets, rec for the refer family
    tasks = dict(
        con.execute("SELECT dataset, list(DISTINCT task ORDER BY task) FROM samples GROUP BY 1").fetchall()
    )
    assert tasks["coda"] == tasks["bdd100k"] == tasks["cctsdb"] == ["ground", "rec"]
    assert tasks["refcoco"] == ["rec"]
    # the embedded traps show up as rejects with their reasons
    reasons = {r[0] for r in con.execute("SELECT DISTINCT reason FROM rejects").fetchall()}
    assert {"no_box2d", "degenerate_box"} <= reasons
    con.close()


def test_rerun_changes_nothing(sample_ws):
    before = snapshot(sample_ws)
    curation.run(sample_ws, None, Console(file=open(os.devnull, "w")), model="fake")
    assert snapshot(sample_ws) == before


def test_score_runs_under_torchrun_score_as_one_process(sample_workspace, tmp_path, monkeypatch):
    """`make curate`'s scorer with two processes (what an idle 2-core CPU gets), over two score runs
    in a row as `make curate` scores five: the same run ids and scores, answer for answer, as one
    process (the second run starts only once the first is folded: DuckDB's one writer)."""
    from curate.score import ScoreConfig

    quiet = Console(file=open(os.devnull, "w"))
    configs = [
        ScoreConfig(model="tiny", n_samples=2, dataset=d, limit=12) for d in ("coda", "bdd100k", "refcoco")
    ]
    got = {}
    for procs in (2, 1):
        ws = Workspace(tmp_path / str(procs))
        ws.root.mkdir()
        shutil.copy2(sample_workspace.db_path, ws.db_path)  # converted, never scored
        runs = curation.score_all(ws, quiet, "tiny", configs, procs)
        with duckdb.connect(str(ws.db_path), read_only=True) as con:
            got[procs] = (
                runs,
                con.execute(
                    "SELECT run_id, sample_id, iou_mean, iou_var, p_sem, s_diff FROM scores ORDER BY 1, 2"
                ).fetchall(),
            )
    assert got[2] == got[1] and len(got[2][0]) == 3 and len(got[2][1]) == 36
    assert curation.score_processes() == 1  # the default: one process (bench_curate_score)
    monkeypatch.setenv("CURATE_SCORE_PROCS", "2")
    assert curation.score_processes() == 2
