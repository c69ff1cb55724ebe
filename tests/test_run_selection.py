"""Which score run each command reads: one rule (`core.views.select_runs`) for tier, manifest,
report, show, sql and the `difficulty` view, printed by each. Per (dataset, split): the latest
finished run of each model; two models on the same split are refused until --model / --run-id."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from core.models.fake import FakeBackend
from core.workspace import Workspace
from curate.cli import app
from curate.score import ScoreConfig, run_score
from curate.tier import TierConfig, run_tier

runner = CliRunner()
BOTH = "score runs: A (coda/val, fake), B (bdd100k/train+val, fake)"


def curate(ws: Workspace, *args: str):
    return runner.invoke(app, [*args, "-w", str(ws.root)])


def ok(res) -> str:
    assert res.exit_code == 0, res.output
    return res.output


def one_line_error(res, *parts: str) -> None:
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
    for p in parts:
        assert p in res.output, res.output


def q(ws: Workspace, sql: str, params=None):
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()


@pytest.fixture(scope="module")
def two_runs(sample_workspace, tmp_path_factory) -> Workspace:
    """CODA scored as run A, then BDD100K as run B (both `--model fake`), tiered by `curate tier`."""
    ws = Workspace(tmp_path_factory.mktemp("two_runs"))
    shutil.copy2(sample_workspace.db_path, ws.db_path)
    for run, dataset in (("A", "coda"), ("B", "bdd100k")):
        ok(curate(ws, "score", "--samples", "4", "--model", "fake", "--dataset", dataset, "--run-id", run))
    for by in ("model", "heuristic"):
        assert BOTH in ok(curate(ws, "tier", "--by", by))
    return ws


@pytest.fixture
def ws(two_runs, tmp_path) -> Workspace:
    shutil.copy2(two_runs.db_path, tmp_path / "curate.duckdb")
    return Workspace(tmp_path)


def sample_of(ws: Workspace, dataset: str) -> str:
    return q(ws, "SELECT min(sample_id) FROM samples WHERE dataset = ? AND task = 'rec'", [dataset])[0][0]


def test_two_score_runs_are_tiered_manifested_and_reported_together(ws):
    got = dict(q(ws, "SELECT run_id, count(*) FROM tiers WHERE scorer = 'model' GROUP BY 1"))
    assert got == dict(q(ws, "SELECT run_id, count(*) FROM scores GROUP BY 1")) and set(got) == {"A", "B"}

    assert BOTH in ok(curate(ws, "manifest"))
    plan = json.loads((ws.root / "manifests" / "plan.json").read_text())
    assert [r["run_id"] for r in plan["source"]["score_runs"]] == ["A", "B"]
    assert {(s["run_id"], s["dataset"]) for s in plan["source"]["selection"]} == {
        ("A", "coda"),
        ("B", "bdd100k"),
    }
    assert {"coda", "bdd100k"} <= set(plan["stages"][-1]["rows_by_dataset"])

    out = ok(curate(ws, "report", "--cards", "0"))
    assert BOTH in out
    page = (ws.root / "reports" / "index.html").read_text()
    n = q(ws, "SELECT count(*) FROM scores")[0][0]
    assert f"{n} tiered samples" in page and "<td>coda</td>" in page and "<td>bdd100k</td>" in page

    res = curate(
        ws,
        "sql",
        "SELECT dataset, run_id, count(*) AS n FROM difficulty WHERE run_id IS NOT NULL GROUP BY ALL ORDER BY 1",
        "-f",
        "csv",
    )
    assert ok(res) and res.stdout.splitlines()[1:] == ["bdd100k,B,779", "coda,A,317"]
    assert BOTH in res.stderr  # the line is on stderr: csv and json stay parseable

    sid = sample_of(ws, "coda")
    assert "score runs: A (coda/val, fake)" in ok(curate(ws, "show", sid, "-o", str(ws.root / "c.png")))


def test_rescoring_a_dataset_with_another_model_is_refused_until_one_is_chosen(ws):
    run_score(
        ws, ScoreConfig(model="other", n_samples=4, dataset="coda", run_id="C"), backend=FakeBackend(seed=1)
    )
    run_tier(ws, TierConfig(), "C")
    clash = "coda/val is scored by 2 models"
    for args in (["tier"], ["manifest"], ["report"], ["show", sample_of(ws, "coda")]):
        one_line_error(curate(ws, *args), clash, "--model", "--run-id")
    # a split no second model scored is unaffected
    assert "score runs: B (bdd100k/val, fake)" in ok(
        curate(ws, "show", sample_of(ws, "bdd100k"), "-o", str(ws.root / "b.png"))
    )
    # the view leaves the clashing split unscored rather than pick a model, and says so
    res = curate(ws, "sql", "SELECT count(run_id) AS n FROM difficulty WHERE dataset = 'coda'", "-f", "csv")
    assert res.stdout.splitlines() == ["n", "0"] and "left out (scored by several models" in res.stderr

    # --model chooses; every command then reads the same runs
    assert BOTH in ok(curate(ws, "tier", "--model", "fake"))
    assert BOTH in ok(curate(ws, "report", "--model", "fake", "--cards", "0"))
    out = ok(curate(ws, "manifest", "--model", "other"))
    assert (
        "score runs: C (coda/val, other)" in out and "curriculum datasets without tiered rows: bdd100k" in out
    )
    # --run-id may mix models across datasets (each split still reads one model)
    out = ok(curate(ws, "manifest", "--run-id", "C", "--run-id", "B"))
    assert "score runs: B (bdd100k/train+val, fake), C (coda/val, other)" in out
    res = curate(
        ws,
        "sql",
        "--run-id",
        "C",
        "--run-id",
        "B",
        "SELECT DISTINCT dataset, run_id, model FROM difficulty WHERE run_id IS NOT NULL ORDER BY 1",
        "-f",
        "csv",
    )
    assert ok(res) and res.stdout.splitlines()[1:] == ["bdd100k,B,fake", "coda,C,other"]
    assert "score runs: B (bdd100k/train+val, fake), C (coda/val, other)" in res.stderr


def test_rescoring_with_the_same_model_takes_the_split_over_everywhere(ws):
    ok(curate(ws, "score", "--samples", "2", "--model", "fake", "--dataset", "coda", "--run-id", "D"))
    sid = sample_of(ws, "coda")
    # not tiered yet: the report says what to run, show and the view read D as well
    one_line_error(curate(ws, "report"), "curate tier --run-id D")
    out = ok(curate(ws, "show", sid, "-o", str(ws.root / "c.png")))
    assert "score runs: D (coda/val, fake)" in out and "untiered" in out
    assert q(ws, "SELECT run_id, tier FROM difficulty WHERE sample_id = ?", [sid]) == [("D", None)]
    assert "score runs: B (bdd100k/train+val, fake), D (coda/val, fake)" in ok(curate(ws, "tier"))
    ok(curate(ws, "report", "--cards", "0"))
    (tier,) = q(
        ws, "SELECT tier FROM tiers WHERE run_id = 'D' AND sample_id = ? AND scorer = 'model'", [sid]
    )[0]
    assert q(ws, "SELECT run_id, tier FROM difficulty WHERE sample_id = ?", [sid]) == [("D", tier)]
    # the older run is still there, by name
    assert "score runs: A (coda/val, fake)" in ok(
        curate(ws, "show", sid, "--run-id", "A", "-o", str(ws.root / "a.png"))
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--run-id", "nope"], "--run-id nope: no finished score run of that id (known: A, B)"),
        (["--run-id", "A", "--model", "other"], "--run-id A is a run of model fake, not --model other"),
        (["--model", "other"], "no finished score run of model other scored"),
    ],
)
def test_bad_run_choices_are_one_line_for_every_command(ws, args, message):
    for cmd in (["tier"], ["manifest"], ["report"], ["show", sample_of(ws, "coda")]):
        one_line_error(curate(ws, *cmd, *args), message)
    if "nope" in args:
        one_line_error(curate(ws, "sql", "SELECT 1", *args[:2]), message.split(" (")[0])


def test_a_named_run_that_a_later_one_replaces_is_refused(ws):
    ok(curate(ws, "score", "--samples", "2", "--model", "fake", "--dataset", "coda", "--run-id", "D"))
    one_line_error(
        curate(ws, "tier", "--run-id", "A", "--run-id", "D"), "--run-id A: a later run of its model (D)"
    )


def test_show_of_a_split_nobody_scored_draws_the_sample_alone(ws, tmp_path):
    sid = sample_of(ws, "cctsdb")
    out = ok(curate(ws, "show", sid, "-o", str(tmp_path / "x.png")))
    assert "score runs: none scored its split" in out and Path(tmp_path / "x.png").is_file()
