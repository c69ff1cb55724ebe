"""The SQL surface: the `difficulty` view, every cookbook query on the sample data, `curate sql` errors."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import duckdb
import pytest
from test_online_difficulty import synthetic_training_run
from test_tier import scored_workspace
from typer.testing import CliRunner

from core.models.backend import FakeBackend
from core.views import COOKBOOK, run_cookbook
from core.workspace import Workspace
from curate.cli import app
from curate.score import ScoreConfig, run_score

runner = CliRunner()
SQL_DOC = Path(__file__).resolve().parents[1] / "docs" / "data-and-sql.md"


@pytest.fixture(scope="module")
def tiered(sample_workspace, tmp_path_factory):
    ws = scored_workspace(sample_workspace, tmp_path_factory.mktemp("cookbook_ws"))
    synthetic_training_run(ws)  # what the training questions read
    return ws


@pytest.mark.parametrize("recipe", COOKBOOK, ids=[r.name for r in COOKBOOK])
def test_each_cookbook_query_answers_on_the_sample_data(tiered, recipe):
    con = duckdb.connect(str(tiered.db_path), read_only=True)  # the stock client, as a user would
    try:
        ((r, cols, rows),) = run_cookbook(con, [recipe.name])
    finally:
        con.close()
    assert rows, f"{recipe.name} returned no rows"
    assert len(cols) >= 2


def test_the_sql_docs_show_every_cookbook_query_verbatim():
    text = SQL_DOC.read_text()
    for r in COOKBOOK:
        assert f"```sql\n{r.sql}\n```" in text, f"docs/data-and-sql.md lacks the current SQL of {r.name}"


def test_difficulty_view_has_one_row_per_sample_with_the_latest_scores(tiered, tmp_path):
    ws = Workspace(tmp_path)
    shutil.copy2(tiered.db_path, tmp_path / "curate.duckdb")

    def q(sql):
        con = duckdb.connect(str(ws.db_path), read_only=True)
        try:
            return con.execute(sql).fetchall()
        finally:
            con.close()

    (n_samples,) = q("SELECT count(*) FROM samples")[0]
    assert q("SELECT count(*), count(DISTINCT sample_id) FROM difficulty") == [(n_samples, n_samples)]
    assert (
        q(
            "SELECT count(*) FROM difficulty WHERE run_id = 't' AND tier IS NOT NULL AND heuristic_tier IS NOT NULL"
        )[0][0]
        == q("SELECT count(*) FROM scores WHERE run_id = 't'")[0][0]
    )
    # a newer run over CODA takes over CODA's rows; it has no tiers yet, so they read null
    run_score(
        ws, ScoreConfig(model="fake", n_samples=2, dataset="coda", run_id="newer"), backend=FakeBackend()
    )
    got = dict(
        q(
            "SELECT dataset, list(DISTINCT run_id) FROM difficulty WHERE dataset IN ('coda', 'bdd100k') GROUP BY 1"
        )
    )
    assert got == {"coda": ["newer"], "bdd100k": ["t"]}
    assert q("SELECT count(*) FROM difficulty WHERE dataset = 'coda' AND tier IS NOT NULL") == [(0,)]
    assert q("SELECT min(n_samples), max(n_samples) FROM difficulty WHERE dataset = 'coda'") == [(2, 2)]


def test_curate_sql_on_the_view_formats_and_errors(tiered):
    w = ["-w", str(tiered.root)]
    res = runner.invoke(app, ["sql", COOKBOOK[0].sql, "-f", "json", *w])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)
    assert {r["dataset"] for r in rows} >= {"coda", "bdd100k"} and set(rows[0]) >= {"easy", "medium", "hard"}
    res = runner.invoke(
        app, ["sql", "SELECT tier, count(*) AS n FROM difficulty GROUP BY 1 ORDER BY 1", "-f", "csv", *w]
    )
    assert res.stdout.splitlines()[0] == "tier,n"
    for sql, msg in (
        ("SELECT no_such_column FROM difficulty", "SQL: Binder Error"),
        ("SELECT * FROM difficulty WHERE", "SQL: Parser Error"),
        ("DELETE FROM tiers", "SQL:"),
    ):
        res = runner.invoke(app, ["sql", sql, *w])
        assert res.exit_code == 1 and msg in res.output and "Traceback" not in res.output
        assert len(res.output.strip().splitlines()) == 1
    con = duckdb.connect(str(tiered.db_path), read_only=True)
    assert con.execute("SELECT count(*) FROM tiers").fetchone()[0] > 0  # the DELETE did nothing
    con.close()


def test_cookbook_sql_is_read_only(tiered):
    for r in COOKBOOK:
        assert not re.search(r"\b(insert|update|delete|drop|create|alter|copy)\b", r.sql, re.I), r.name


def test_curate_sql_cookbook_prints_every_question_with_its_output(tiered):
    res = runner.invoke(app, ["sql", "--cookbook", "-w", str(tiered.root)])
    assert res.exit_code == 0, res.output
    for i, r in enumerate(COOKBOOK, 1):
        assert f"**{i}. {r.question}**" in res.stdout and f"```sql\n{r.sql}\n```" in res.stdout
    res = runner.invoke(app, ["sql", "SELECT 1", "--cookbook", "-w", str(tiered.root)])
    assert res.exit_code == 1 and "one of them" in res.output
