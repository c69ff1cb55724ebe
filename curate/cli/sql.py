"""`curate sql`: a read-only query on the workspace database (or the SQL cookbook)."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import Annotated

import duckdb
import typer
from rich.table import Table

from core import views
from core.cli_options import (
    WorkspaceOpt,
    console,
    fail,
)
from core.errors import CurateError
from core.workspace import Workspace


def sql(
    query: Annotated[str | None, typer.Argument(help="SQL to run on the workspace database.")] = None,
    format: Annotated[str, typer.Option("--format", "-f", help="table, csv or json.")] = "table",
    cookbook: Annotated[
        bool,
        typer.Option(help="Print the SQL cookbook (markdown): each question, its SQL, its output here."),
    ] = False,
    run_id: Annotated[
        list[str] | None,
        typer.Option(
            help="Score run the difficulty view reads (repeatable; default: the rule every command prints)."
        ),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Run a read-only SQL query on workspace/curate.duckdb (or the cookbook's queries)."""
    if (query is None) == (not cookbook):
        fail("give a query or --cookbook (one of them)")
    if format not in ("table", "csv", "json"):
        fail(f"--format {format!r}: choose table, csv or json")
    try:
        with Workspace(workspace).connect(read_only=True) as con:
            runs_line = views.point_difficulty(con, run_id or ())
            if cookbook:
                sys.stdout.write(views.cookbook_markdown(con) + "\n")
                return
            try:
                rel = con.sql(query)
                if rel is None:
                    fail("query returned no result set")
                cols, rows = rel.columns, rel.fetchall()
            except duckdb.Error as e:
                fail(f"SQL: {sql_error(e)}")
    except CurateError as e:
        fail(str(e))
    if format == "json":
        sys.stdout.write(json.dumps([dict(zip(cols, r, strict=True)) for r in rows], default=str) + "\n")
    elif format == "csv":
        w = csv.writer(sys.stdout, lineterminator="\n")
        w.writerow(cols)
        w.writerows(rows)
    else:
        t = Table()
        for c in cols:
            t.add_column(c)
        for r in rows:
            t.add_row(*("" if v is None else str(v) for v in r))
        console.print(t)
        console.print(f"{len(rows)} rows")
    if runs_line and (run_id or "difficulty" in query.lower()):  # on stderr: csv / json stay parseable
        typer.echo(runs_line, err=True)


def sql_error(e: duckdb.Error) -> str:
    """DuckDB's message on one line with its hints (`Did you mean "samples"?`, `Candidate
    bindings: ...`); the `LINE 1: ...` echo of the query and its caret are left out."""
    lines = str(e).splitlines()
    cut = next((i for i, line in enumerate(lines) if line.startswith("LINE ")), len(lines))
    return " ".join(line.strip() for line in lines[:cut] if line.strip())
