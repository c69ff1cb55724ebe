"""`make curate` end to end on the embedded sample data: every format converts, reruns change nothing."""

from __future__ import annotations

import os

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
