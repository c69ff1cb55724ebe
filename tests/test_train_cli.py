"""`train eval` end to end through the CLI on the sample workspace (fake model: fast, deterministic)."""

from __future__ import annotations

import json
import tomllib

from typer.testing import CliRunner

from train.cli import app

runner = CliRunner()


def test_train_eval_writes_the_table_and_json(sample_workspace, tmp_path):
    out = tmp_path / "eval"
    res = runner.invoke(
        app,
        [
            "eval",
            "--model",
            "fake",
            "--dataset",
            "cctsdb",
            "-w",
            str(sample_workspace.root),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "| by | group | n | Acc@0.5 | mean IoU | AP | AP50 | format |" in res.output
    data = json.loads((out / "eval.json").read_text())
    assert "| **all** |" in (out / "eval.md").read_text()
    assert data["overall"]["n"] > 0 and 0.0 <= data["overall"]["acc50"] <= 1.0


def test_train_eval_bad_input_is_one_line(sample_workspace):
    res = runner.invoke(
        app, ["eval", "--model", "fake", "--dataset", "nope", "-w", str(sample_workspace.root)]
    )
    assert res.exit_code != 0 and "no samples" in res.output and "Traceback" not in res.output
    res = runner.invoke(
        app, ["eval", "--model", "/no/such/model", "--dataset", "coda", "-w", str(sample_workspace.root)]
    )
    assert res.exit_code != 0 and "model folder not found" in res.output


# ----------------------------------------------------------------------------------------------
# every evaluation its own run folder; a finished one is not written over unless asked


def eval_runs(ws) -> dict[str, dict]:
    root = ws.root / "runs" / "eval"
    return {p.name: json.loads((p / "eval.json").read_text()) for p in sorted(root.iterdir())}


def test_eval_of_two_trained_models_keeps_both_outputs(fresh_workspace, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    import data_schemas as ds
    from core.models.backend import EMBEDDED_TINY
    from train.data import from_workspace

    rows = from_workspace(fresh_workspace, "coda", None)[:3]
    m = tmp_path / "m.parquet"
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST), m)
    models = []
    for run in ("a", "b"):  # two `train run` outputs: runs/<id>/model, the same folder name
        shutil.copytree(EMBEDDED_TINY, tmp_path / run / "model")
        models.append(str(tmp_path / run / "model"))
    for model in models:
        res = runner.invoke(
            app, ["eval", "--model", model, "--manifest", str(m), "-w", str(fresh_workspace.root)]
        )
        assert res.exit_code == 0, res.output
    runs = eval_runs(fresh_workspace)
    assert len(runs) == 2 and sorted(r["meta"]["model"] for r in runs.values()) == sorted(models)
    for name, r in runs.items():
        cfg = tomllib.loads((fresh_workspace.root / "runs" / "eval" / name / "config.toml").read_text())
        assert (
            name.startswith("eval-") and cfg["model"] == r["meta"]["model"] and cfg["manifests"] == [str(m)]
        )


def test_eval_run_id_names_the_output_and_a_finished_one_is_kept(fresh_workspace):
    w = ["-w", str(fresh_workspace.root)]
    args = ["eval", "--model", "fake", "--dataset", "cctsdb", *w]
    assert runner.invoke(app, args).exit_code == 0 and runner.invoke(app, args).exit_code == 0
    assert len(eval_runs(fresh_workspace)) == 2  # the same second twice: two folders
    res = runner.invoke(app, [*args, "--run-id", "baseline"])
    assert res.exit_code == 0 and "run baseline:" in res.output
    path = fresh_workspace.root / "runs" / "eval" / "baseline" / "eval.json"
    before = path.stat().st_mtime_ns
    res = runner.invoke(app, [*args, "--run-id", "baseline"])
    assert (
        res.exit_code == 1 and "eval run baseline is finished" in res.output and "--overwrite" in res.output
    )
    assert len(res.output.strip().splitlines()) == 1 and path.stat().st_mtime_ns == before
    assert runner.invoke(app, [*args, "--run-id", "baseline", "--overwrite"]).exit_code == 0
    assert path.stat().st_mtime_ns != before
    res = runner.invoke(app, [*args, "--run-id", "../elsewhere"])
    assert res.exit_code == 1 and "plain folder name" in res.output
