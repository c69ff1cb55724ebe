"""`curate report`: every picture is written, readable, shown by the HTML page; reruns touch nothing."""

from __future__ import annotations

import re

import pytest
from PIL import Image
from test_tier import scored_workspace
from typer.testing import CliRunner

from core.models.fake import FakeBackend
from core.workspace import Workspace
from curate.cli import app
from curate.manifest import ManifestConfig, run_manifest
from curate.report import FIGURES, ReportError, run_report
from curate.score import ScoreConfig, run_score

runner = CliRunner()


@pytest.fixture(scope="module")
def reported(sample_workspace, tmp_path_factory):
    ws = scored_workspace(sample_workspace, tmp_path_factory.mktemp("report_ws"))
    run_manifest(ws, ManifestConfig(run_ids=("t",)))
    return ws, run_report(ws, ["t"])


def test_every_picture_is_a_real_png_and_the_page_shows_each(reported):
    ws, out = reported
    assert out.out_dir == ws.root / "reports"
    names = {f.name for f in out.files}
    assert names == {*FIGURES, "index.html"}
    for name in FIGURES:
        with Image.open(out.out_dir / name) as im:
            assert im.format == "PNG" and im.width >= 500 and im.height >= 300
            # not a blank canvas: a drawn figure has many distinct colours
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 16) or range(1 << 16)) > 50
    page = (out.out_dir / "index.html").read_text()
    assert set(re.findall(r'<img src="([^"]+)"', page)) == set(FIGURES)
    assert "Score run(s) <code>t</code>" in page and "curriculum schedule" in page
    for dataset in ("coda", "bdd100k", "refcoco"):
        assert f"<td>{dataset}</td>" in page


def test_rerun_changes_no_file(reported):
    ws, _ = reported
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (ws.root / "reports").iterdir()}
    again = run_report(ws, ["t"])
    assert again.changed == []
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (ws.root / "reports").iterdir()} == before


def test_without_manifests_the_stage_picture_is_left_out(reported, tmp_path):
    import shutil

    ws = Workspace(tmp_path)
    shutil.copy2(reported[0].db_path, tmp_path / "curate.duckdb")
    out = run_report(ws, ["t"])
    assert "stages.png" not in {f.name for f in out.files}
    assert "stages.png" not in (tmp_path / "reports" / "index.html").read_text()


def test_report_cli_and_its_errors(reported, fresh_workspace):
    ws, _ = reported
    res = runner.invoke(app, ["report", "-w", str(ws.root), "--run-id", "t"])
    assert res.exit_code == 0, res.output
    assert "index.html" in res.output and "unchanged" in res.output
    res = runner.invoke(app, ["report", "-w", str(ws.root), "--run-id", "nope"])
    assert res.exit_code == 1 and "no finished score run" in res.output
    assert len(res.output.strip().splitlines()) == 1
    # a finished run without tiers: the error says which command to run

    run_score(
        fresh_workspace,
        ScoreConfig(model="fake", n_samples=2, dataset="cctsdb", run_id="u"),
        backend=FakeBackend(),
    )
    with pytest.raises(ReportError, match="curate tier --run-id u"):
        run_report(fresh_workspace, ["u"])
