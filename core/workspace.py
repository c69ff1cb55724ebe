"""The workspace on disk: Parquet files written atomically, and the DuckDB file users query.

DuckDB has one writer. Every table in ``curate.duckdb`` is a real table (not a view over Parquet
paths), so the file is self-contained: open it with the stock ``duckdb`` client from anywhere.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import data_schemas as ds
from core import views
from core.errors import CurateError

ENV = "CURATE_WORKSPACE"
_UMASK = os.umask(0)
os.umask(_UMASK)
DEFAULT = "workspace"
# Tables that only derived stages write: an old, empty copy with other columns is recreated.
DERIVED = ("tiers", "tier_runs")


class WorkspaceError(CurateError):
    """A workspace problem the user can fix (locked, read-only, corrupt): reported as one line."""


class Workspace:
    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root or os.environ.get(ENV) or DEFAULT)

    @property
    def db_path(self) -> Path:
        return self.root / "curate.duckdb"

    def parquet_dir(self, dataset: str) -> Path:
        return self.root / "parquet" / dataset

    def table_path(self, dataset: str, table: str) -> Path:
        return self.parquet_dir(dataset) / f"{table}.parquet"

    def score_dir(self, run_id: str) -> Path:
        """A score run's parts and config (``curate score``), until they are folded into the tables."""
        return self.root / "scores" / run_id

    @contextmanager
    def connect(self, read_only: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:
        if read_only and not self.db_path.exists():
            raise WorkspaceError(f"{self.db_path}: no database yet (run `curate convert` first)")
        created = not self.db_path.exists()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            con = duckdb.connect(str(self.db_path), read_only=read_only)
        except (duckdb.IOException, OSError) as e:
            if created:  # a database file cut short while being created (disk full) holds nothing
                for p in (self.db_path, self.db_path.with_name(self.db_path.name + ".wal")):
                    p.unlink(missing_ok=True)
            raise WorkspaceError(f"{self.db_path}: cannot open database: {_first_line(e)}") from None
        try:
            if read_only:
                yield con
                return
            for name in ds.TABLES:
                con.execute(ds.duckdb_ddl(name))
                cols = [r[0] for r in con.execute(f'DESCRIBE "{name}"').fetchall()]
                for alter in ds.duckdb_add_columns(name, cols):  # a database of an older version
                    con.execute(alter)
            _recreate_derived(con)
            with views.maintained(con):  # the difficulty view, kept current around every write
                yield con
        except duckdb.IOException as e:  # the write itself failed (disk full): transactions rolled back
            raise WorkspaceError(f"{self.db_path}: cannot write database: {_first_line(e)}") from None
        finally:
            con.close()

    def replace_dataset(self, dataset: str, splits: Iterable[str], tables: dict[str, pa.Table]) -> None:
        """Replace the rows of ``dataset`` x ``splits`` in its Parquet files and in DuckDB.

        Rows of other splits of the same dataset (converted by an earlier run) are kept, so
        ``convert coda --root CODA/val`` then ``--root CODA/test`` accumulate; ``convert_runs`` is a
        history and only ever appended to. Parquet files are written to temporary names and renamed
        only when all are complete; the DuckDB update is one transaction.
        """
        splits = sorted(set(splits))
        merged: dict[str, pa.Table] = {}
        for name, new in tables.items():
            schema = ds.TABLES[name]
            new = ds.conform(new, schema)
            path = self.table_path(dataset, name)
            if path.exists():
                old = read_parquet(path, schema)
                new = pa.concat_tables([old.filter(_kept(name, old.column("split"), splits)), new])
            merged[name] = new
        staged: list[tuple[Path, str]] = []
        try:  # every file staged, then the database, then the renames: a failure on the way (disk
            # full, locked database) leaves the old files, the old rows and no temp file
            for n, t in merged.items():
                staged.append((write_parquet_staged(t, self.table_path(dataset, n), ds.TABLES[n]), n))
            with self.connect() as con:
                replace_rows(con, {"dataset": dataset}, merged)
            for tmp, name in staged:
                _replace(tmp, self.table_path(dataset, name))
        finally:
            for tmp, _ in staged:
                tmp.unlink(missing_ok=True)

    def replaced_rows(self, dataset: str, splits: Iterable[str]) -> dict[str, int]:
        """The rows per table that ``replace_dataset(dataset, splits, ...)`` would replace now."""
        splits = sorted(set(splits))
        out = {}
        for name in ds.PER_DATASET:
            path = self.table_path(dataset, name)
            if name != "convert_runs" and path.exists():
                col = read_parquet(path, ds.TABLES[name], columns=["split"]).column("split")
                out[name] = len(col) - (pc.sum(_kept(name, col, splits)).as_py() or 0)
        return {n: k for n, k in out.items() if k}

    def read_table(self, dataset: str, name: str) -> pa.Table | None:
        """One of a dataset's tables, or None before its first conversion."""
        path = self.table_path(dataset, name)
        return read_parquet(path, ds.TABLES[name]) if path.exists() else None


def _kept(name: str, split: pa.ChunkedArray, splits: list[str]) -> pa.Array:
    """Which rows of a dataset's table a conversion of ``splits`` keeps."""
    if name == "convert_runs":  # the history
        return pa.array([True] * len(split))
    keep = pc.invert(pc.fill_null(pc.is_in(split, pa.array(splits, pa.string())), False))
    if name == "rejects":  # whole-file rejects (split null) of this dataset are replaced too
        keep = pc.and_(keep, pc.is_valid(split))
    return keep


def stored_label_quality(con: duckdb.DuckDBPyConnection, alias: str = "sc", issue: bool = True) -> str:
    """The SELECT terms of ``scores``' label quality (and ``label_issue``): the columns, or nulls
    where a read-only open meets a database no writer has opened since they were added (a writable
    open adds them)."""
    have = {r[0] for r in con.execute("DESCRIBE scores").fetchall()}
    if "label_quality" in have:
        return f"{alias}.label_quality" + (f", {alias}.label_issue" if issue else "")
    return "NULL::DOUBLE AS label_quality" + (", NULL::VARCHAR AS label_issue" if issue else "")


def _recreate_derived(con: duckdb.DuckDBPyConnection) -> None:
    """An empty derived table of an older schema is recreated; one holding rows is the user's to drop."""
    for name in DERIVED:
        cols = [r[0] for r in con.execute(f'DESCRIBE "{name}"').fetchall()]
        if cols != ds.TABLES[name].names:
            (n,) = con.execute(f'SELECT count(*) FROM "{name}"').fetchone()
            if n:
                raise WorkspaceError(
                    f"table {name} has columns {cols}, this version writes {ds.TABLES[name].names}: "
                    f"DROP TABLE {name} and re-run `curate tier`"
                )
            con.execute(f'DROP TABLE "{name}"')
            con.execute(ds.duckdb_ddl(name))


def replace_rows(con: duckdb.DuckDBPyConnection, where: dict[str, str], tables: dict[str, pa.Table]) -> None:
    """In one transaction, for each table: delete the rows matching every ``column = value`` of
    ``where`` and insert ``tables[name]`` (already conformed) in their place."""
    cond = " AND ".join(f'"{c}" = ?' for c in where)
    con.execute("BEGIN TRANSACTION")
    try:
        for name, table in tables.items():
            con.execute(f'DELETE FROM "{name}" WHERE {cond}', list(where.values()))
            con.register("_new", table)
            con.execute(f'INSERT INTO "{name}" SELECT * FROM _new')
            con.unregister("_new")
        con.execute("COMMIT")
    except Exception:
        con.execute("ROLLBACK")
        raise


def write_parquet_staged(table: pa.Table, path: Path, schema: pa.Schema) -> Path:
    """Write ``table`` (conformed to ``schema``) to a temporary file beside ``path``; return it."""
    table = ds.conform(table, schema)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise WorkspaceError(f"{path}: cannot write: {_os_reason(e)}") from None
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary shared files
        with os.fdopen(fd, "wb") as f:
            pq.write_table(table, f, compression="zstd")
            f.flush()
            os.fsync(f.fileno())
    except BaseException as e:
        os.unlink(tmp)
        if isinstance(e, OSError):  # disk full, file too large, I/O error: the user's to fix
            raise WorkspaceError(f"{path}: cannot write: {_os_reason(e)}") from None
        raise
    return Path(tmp)


def write_file_atomic(path: Path, data: bytes | str) -> Path:
    """Write ``data`` (str: UTF-8) to ``path`` through a temporary sibling and a rename: a reader
    sees the old file or the whole new one, and the temporary file never outlives a failure. The
    file gets the ordinary mode (not mkstemp's 0600). ``OSError`` propagates to the caller."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_parquet(table: pa.Table, path: Path, schema: pa.Schema) -> None:
    """Atomic write: readers see the old file or the complete new one, never a partial one."""
    tmp = write_parquet_staged(table, path, schema)
    try:
        _replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _replace(tmp: Path, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except OSError as e:
        raise WorkspaceError(f"{path}: cannot write: {_os_reason(e)}") from None


def _first_line(e: BaseException) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _os_reason(e: OSError) -> str:
    return e.strerror or str(e).splitlines()[0] or type(e).__name__


def read_parquet(path: Path, schema: pa.Schema, columns: list[str] | None = None) -> pa.Table:
    """A table file conformed to ``schema`` (or only ``columns`` of it); nullable columns an older
    version did not write yet read as null."""
    try:
        if columns is not None:
            return pq.read_table(path, columns=columns)
        table = pq.read_table(path)
        for field in schema:
            if field.nullable and field.name not in table.column_names:
                table = table.append_column(field.name, pa.nulls(table.num_rows, field.type))
        return ds.conform(table, schema)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise WorkspaceError(
            f"{path}: unreadable or not a {schema.metadata[b'table'].decode()} table: {e}"
        ) from None


def now() -> datetime:
    return datetime.now(UTC)


LATEST_RUN_SQL = "SELECT run_id FROM score_runs WHERE finished_at IS NOT NULL ORDER BY finished_at DESC, run_id DESC LIMIT 1"


def finished_score_run(con: duckdb.DuckDBPyConnection, run_id: str | None) -> str | None:
    """The one score-run resolver: ``run_id`` if it names a finished score run, the latest finished
    run when ``run_id`` is None, else None (also in a database without ``score_runs`` yet)."""
    try:
        if run_id is None:
            rows = con.execute(LATEST_RUN_SQL).fetchall()
            return rows[0][0] if rows else None
        rows = con.execute("SELECT finished_at FROM score_runs WHERE run_id = ?", [run_id]).fetchall()
    except duckdb.CatalogException:
        return None
    return run_id if rows and rows[0][0] is not None else None


def to_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)
