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


def test_score_stage_under_torchrun_scores_as_one_process(sample_workspace, tmp_path, monkeypatch):
    """`make curate`'s score stage with two scorer processes (what an idle 2-core CPU gets): the same
    run ids and the same scores, answer for answer, as the one-process stage."""
    quiet = Console(file=open(os.devnull, "w"))
    got = {}
    for procs in ("2", "1"):
        ws = Workspace(tmp_path / procs)
        ws.root.mkdir()
        shutil.copy2(sample_workspace.db_path, ws.db_path)  # converted, never scored
        monkeypatch.setenv("CURATE_SCORE_PROCS", procs)
        assert curation.score_processes("fake") == int(procs)
        (run_id,) = curation.score_stage(ws, quiet, "fake")
        with duckdb.connect(str(ws.db_path), read_only=True) as con:
            got[procs] = (
                run_id,
                con.execute(
                    "SELECT sample_id, iou_mean, iou_var, p_sem, s_diff FROM scores WHERE run_id = ? ORDER BY 1",
                    [run_id],
                ).fetchall(),
            )
    assert got["2"] == got["1"] and len(got["2"][1]) > 1000
