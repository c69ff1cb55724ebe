"""The command line: names cannot drift, errors are one line, sql output formats, layers point down."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest
from conftest import coda_ann, coda_image
from typer.main import get_command
from typer.testing import CliRunner

from pipelines.cli import app  # the installed `curate`: the library's commands, sample and pipeline

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
# each layer imports only its own package and the layers before it; curate and train are siblings
LAYERS = (("data_schemas",), ("core",), ("curate", "train"), ("pipelines",), ("bench",))
PACKAGES = [pkg for layer in LAYERS for pkg in layer]


def command_names(typer_app):
    return sorted(get_command(typer_app).commands)


@pytest.mark.parametrize("name", command_names(app))
def test_every_command_has_help(name):
    res = runner.invoke(app, [name, "--help"])
    assert res.exit_code == 0, res.output
    assert "--workspace" in res.output or name == "sample"


def test_convert_prints_counts_and_sql_reads_them(coda_root, tmp_path):
    root = coda_root([coda_image(0)], [coda_ann(1, 0, [10, 10, 30, 60]), coda_ann(2, 0, [5, 5, 0, 3])])
    ws = tmp_path / "ws"
    res = runner.invoke(app, ["convert", "coda", "--root", str(root), "-w", str(ws)])
    assert res.exit_code == 0, res.output
    assert "records in = out + rejected" in res.output and "degenerate_box" in res.output

    res = runner.invoke(
        app, ["sql", "SELECT reason, count(*) AS n FROM rejects GROUP BY 1", "-w", str(ws), "-f", "json"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout) == [{"reason": "degenerate_box", "n": 1}]

    res = runner.invoke(
        app,
        ["sql", "SELECT task, count(*) AS n FROM samples GROUP BY 1 ORDER BY 1", "-w", str(ws), "-f", "csv"],
    )
    assert res.stdout.splitlines() == ["task,n", "ground,1", "rec,1"]

    res = runner.invoke(app, ["sql", "SELECT category FROM objects", "-w", str(ws)])
    assert "car" in res.stdout and "1 rows" in res.stdout


def test_env_var_sets_the_workspace(coda_root, tmp_path, monkeypatch):
    root = coda_root([coda_image(0)], [coda_ann(1, 0, [10, 10, 30, 60])])
    monkeypatch.setenv("CURATE_WORKSPACE", str(tmp_path / "envws"))
    assert runner.invoke(app, ["convert", "coda", "--root", str(root)]).exit_code == 0
    assert (tmp_path / "envws" / "curate.duckdb").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["sql", "SELEC nonsense"], "SQL: Parser Error"),
        (["sql", "SELECT * FROM no_such_table"], "SQL: Catalog Error"),
        (["sql", "SELECT 1", "-f", "xml"], "--format"),
        (["convert", "kitti", "--root", "."], "unknown dataset"),
        (["convert", "coda", "--root", "/no/such/dir"], "not a directory"),
        (["convert", "coda"], "give --root"),
        (["convert", "bdd100k", "--ann", "x.json", "--image-size", "big"], "--image-size"),
    ],
)
def test_errors_are_one_line_without_traceback(args, message, tmp_path, coda_root):
    ws = tmp_path / "ws"
    root = coda_root([coda_image(0)], [])
    runner.invoke(app, ["convert", "coda", "--root", str(root), "-w", str(ws)])
    res = runner.invoke(app, [*args, "-w", str(ws)])
    assert res.exit_code != 0
    assert message in res.output
    assert "Traceback" not in res.output
    assert len([line for line in res.output.splitlines() if line.strip()]) == 1


def test_sql_on_an_empty_workspace(tmp_path):
    res = runner.invoke(app, ["sql", "SELECT 1", "-w", str(tmp_path / "none")])
    assert res.exit_code != 0 and "no database yet" in res.output


def test_sql_is_read_only(coda_root, tmp_path):
    ws = tmp_path / "ws"
    runner.invoke(app, ["convert", "coda", "--root", str(coda_root([coda_image(0)], [])), "-w", str(ws)])
    res = runner.invoke(app, ["sql", "DELETE FROM images", "-w", str(ws)])
    assert res.exit_code != 0 and "read-only" in res.output


def test_the_library_layers_only_import_down():
    """No module of a layer imports a later layer, at the top or inside a function."""
    bad = []
    for i, layer in enumerate(LAYERS):
        below = {pkg for lower in LAYERS[:i] for pkg in lower}
        for package in layer:
            bad += _imports_outside(package, below | {package})
    assert not bad, bad


def _imports_outside(package: str, allowed: set[str]) -> list[str]:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            outside = [n for n in names if n.split(".")[0] in set(PACKAGES) - allowed]
            bad += [f"{path.relative_to(ROOT)}: {n}" for n in outside]
    return bad


def test_the_library_commands_need_no_pipelines():
    import curate.cli
    import train.cli

    assert {"sample", "pipeline"} & set(get_command(curate.cli.app).commands) == set()
    assert {"convert", "score", "sql", "sample", "pipeline"} <= set(command_names(app))
    assert get_command(train.cli.app).commands
