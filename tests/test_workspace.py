"""Writing conversions to the workspace: atomic Parquet, DuckDB registration, idempotent reruns."""

from __future__ import annotations

import os
import subprocess
import sys

import duckdb
import pyarrow.parquet as pq
import pytest
from conftest import coda_ann, coda_image

import data_schemas as ds
from core.workspace import Workspace, WorkspaceError, now, write_parquet
from curate.convert import ConvertOptions, convert, write


def run(ws, root, **kw):
    res = convert("coda", root, **kw)
    write(ws, res, ConvertOptions(), now())
    return res


def counts(ws):
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        return {
            t: con.execute(f"SELECT split, count(*) FROM {t} GROUP BY split ORDER BY split").fetchall()
            for t in ("images", "objects", "samples", "rejects")
        }
    finally:
        con.close()


@pytest.fixture
def two_splits(coda_root):
    val = coda_root(
        [coda_image(0), coda_image(1)], [coda_ann(1, 0, [10, 10, 30, 60]), coda_ann(2, 1, [0, 0, 0, 0])]
    )
    test = coda_root([coda_image(5)], [coda_ann(7, 5, [20, 20, 30, 30])], name="test")
    return val, test


def test_written_files_match_schemas_and_duckdb_holds_them(tmp_path, two_splits):
    ws = Workspace(tmp_path / "ws")
    res = run(ws, two_splits[0])
    for name in ("images", "objects", "samples", "rejects", "convert_runs"):
        f = pq.read_table(ws.table_path("coda", name))
        assert f.schema.equals(ds.TABLES[name], check_metadata=True), name
        assert f.schema.metadata[b"schema_version"] == str(ds.SCHEMA_VERSION).encode()
    c = counts(ws)
    assert c["images"] == [("val", 2)]
    assert c["rejects"] == [("val", 1)]
    assert c["samples"] == [("val", res.samples.num_rows)]
    con = duckdb.connect(str(ws.db_path), read_only=True)
    rows = con.execute("SELECT kind, n_in, n_out, n_rejected FROM convert_runs ORDER BY kind").fetchall()
    assert ("object", 2, 1, 1) in rows and ("image", 2, 2, 0) in rows
    # boxes are a real DOUBLE[4] in SQL
    assert con.execute("SELECT bbox[3] - bbox[1] FROM objects").fetchone()[0] == 30.0
    con.close()


def test_reconversion_is_idempotent_and_splits_accumulate(tmp_path, two_splits):
    ws = Workspace(tmp_path / "ws")
    val, test = two_splits
    run(ws, val)
    first = counts(ws)
    run(ws, val)
    assert counts(ws) == first  # same rows, not doubled
    run(ws, test)
    after = counts(ws)
    assert after["images"] == [("test", 1), ("val", 2)]
    run(ws, val)
    assert counts(ws) == after
    assert pq.read_table(ws.table_path("coda", "images")).num_rows == 3


def test_other_datasets_are_untouched(tmp_path, two_splits):
    ws = Workspace(tmp_path / "ws")
    res = run(ws, two_splits[0])
    other = res.images.set_column(1, "dataset", res.images.column("dataset").cast("string"))
    ws.replace_dataset(
        "other", ["val"], {"images": other.set_column(1, "dataset", [["other"] * other.num_rows])}
    )
    run(ws, two_splits[0])
    con = duckdb.connect(str(ws.db_path), read_only=True)
    assert con.execute("SELECT dataset, count(*) FROM images GROUP BY 1 ORDER BY 1").fetchall() == [
        ("coda", 2),
        ("other", 2),
    ]
    con.close()


def test_atomic_write_leaves_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "t.parquet"
    good = ds.TABLES["rejects"].empty_table()
    write_parquet(good, path, ds.REJECTS)
    before = path.read_bytes()
    with pytest.raises(ValueError):
        write_parquet(ds.IMAGES.empty_table(), path, ds.REJECTS)  # wrong columns
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.parquet"]  # no temp file left
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # an ordinary file, not mkstemp's 0600


def test_locked_database_is_one_line(tmp_path, two_splits):
    ws = Workspace(tmp_path / "ws")
    run(ws, two_splits[0])
    # another process holds the file (DuckDB shares one instance within a process)
    code = f"import duckdb, time; c = duckdb.connect({str(ws.db_path)!r}); print('held', flush=True); time.sleep(60)"
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    try:
        with pytest.raises(WorkspaceError, match="cannot open database") as e:
            with ws.connect():
                pass
        assert "\n" not in str(e.value)
    finally:
        holder.kill()
        holder.wait()
