"""`curate score` as users meet it (issue 28): runs that score nothing, skips that heal, Ctrl-C,
hints on mistakes, progress, a warning on real photographs, and the CPU cost of the first steps."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import duckdb
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from core.models import hf as hf_mod
from core.models.backend import SYNTHETIC_SIZES, load_backend, model_source, synthetic_world_note
from core.models.fake import FakeBackend
from core.models.protocol import BackendError, Request
from core.models.sampling import sample
from curate.score import ScoreConfig, run_score
from pipelines.cli import app

runner = CliRunner()
REAL = Path("/work/shared/data/real")


def db_rows(ws: Path, sql: str):
    con = duckdb.connect(str(ws / "curate.duckdb"), read_only=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.strip()]


@pytest.fixture
def no_images(tmp_path):
    """A workspace converted with --no-check-images from a COCO file whose two images are absent."""
    root = tmp_path / "CODA" / "val"
    (root / "images").mkdir(parents=True)
    ann = {
        "images": [{"id": i, "file_name": f"{i:04d}.jpg", "width": 320, "height": 180} for i in (1, 2)],
        "annotations": [
            {"id": i, "image_id": i, "category_id": 3, "bbox": [20, 30, 60, 40], "iscrowd": 0} for i in (1, 2)
        ],
        "categories": [{"id": 3, "name": "car"}],
    }
    (root / "annotations.json").write_text(json.dumps(ann))
    ws = tmp_path / "ws"
    res = runner.invoke(app, ["convert", "coda", "--root", str(root), "--no-check-images", "-w", str(ws)])
    assert res.exit_code == 0, res.output
    return ws, root / "images"


SCORE = ["score", "--model", "fake", "--samples", "2", "--run-id", "r"]


# ---------------------------------------------------------------------------------- defect 1
def test_a_run_that_scores_nothing_says_why_and_scores_the_samples_once_the_images_exist(no_images):
    ws, images = no_images
    (n,) = db_rows(ws, "SELECT count(*) FROM samples")[0]
    res = runner.invoke(app, [*SCORE, "-w", str(ws)])
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    assert f"0 samples scored, {n} skipped" in res.output
    (skip,) = [line for line in lines(res.output) if "skipped:" in line]
    assert f"{n} samples skipped: image file missing ({images / '0001.jpg'}, and 1 more)" in skip
    assert "add the images" in skip and "rerun the same command" in skip
    assert db_rows(ws, "SELECT n_scored, (SELECT count(*) FROM score_skips) FROM score_runs") == [(0, n)]

    res = runner.invoke(app, [*SCORE, "-w", str(ws)])  # nothing changed: nothing to do, still said
    assert "already finished: nothing to do" in res.output and "image file missing" in res.output

    Image.new("RGB", (320, 180), (60, 60, 60)).save(images / "0001.jpg")
    res = runner.invoke(app, [*SCORE, "-w", str(ws)])  # half the reason gone: those are scored
    assert res.exit_code == 0, res.output
    scored = db_rows(ws, "SELECT count(*) FROM scores WHERE run_id = 'r'")[0][0]
    skipped = db_rows(ws, "SELECT count(*) FROM score_skips WHERE run_id = 'r'")[0][0]
    assert 0 < scored < n and scored + skipped == n  # rows in = scored + skipped
    assert f"{scored} samples scored" in res.output and "0002.jpg" in res.output

    Image.new("RGB", (320, 180), (60, 60, 60)).save(images / "0002.jpg")
    assert runner.invoke(app, [*SCORE, "-w", str(ws)]).exit_code == 0
    assert db_rows(ws, "SELECT n_scored FROM score_runs WHERE run_id = 'r'") == [(n,)]
    assert db_rows(ws, "SELECT count(*), count(DISTINCT sample_id) FROM scores") == [(n, n)]
    assert db_rows(ws, "SELECT count(*) FROM rollouts") == [(2 * n,)]
    assert db_rows(ws, "SELECT count(*) FROM score_skips") == [(0,)]
    res = runner.invoke(app, [*SCORE, "-w", str(ws)])
    assert "already finished: nothing to do" in res.output and "skipped" not in res.output


def test_a_retried_sample_gets_the_answers_an_unbroken_run_gives(no_images, tmp_path):
    ws, images = no_images
    clean = tmp_path / "clean"
    shutil.copytree(ws, clean)
    assert runner.invoke(app, [*SCORE, "-w", str(ws)]).exit_code == 0  # every image missing
    for name in ("0001.jpg", "0002.jpg"):
        Image.new("RGB", (320, 180), (60, 60, 60)).save(images / name)
    assert runner.invoke(app, [*SCORE, "-w", str(ws)]).exit_code == 0  # retried
    assert runner.invoke(app, [*SCORE, "-w", str(clean)]).exit_code == 0  # images there from the start
    q = "SELECT sample_id, k, text, iou FROM rollouts ORDER BY ALL"
    assert db_rows(ws, q) == db_rows(clean, q)


# ---------------------------------------------------------------------------------- defect 7
def test_ctrl_c_says_how_much_is_kept_exits_130_and_the_rerun_resumes(fresh_workspace, monkeypatch):
    ws = str(fresh_workspace.root)
    args = ["score", "--model", "fake", "-G", "2", "--dataset", "coda", "--limit", "48"]
    args += ["--part-size", "8", "--batch-size", "4", "--run-id", "c", "-w", ws]
    real, calls = FakeBackend.sample, []

    def interrupted(self, requests, k, gen):
        calls.append(1)
        if len(calls) == 5:  # the third part's first batch: two parts (16 samples) are written
            raise KeyboardInterrupt
        return real(self, requests, k, gen)

    monkeypatch.setattr(FakeBackend, "sample", interrupted)
    res = runner.invoke(app, args)
    assert res.exit_code == 130
    assert lines(res.output)[-1] == "interrupted: 16/48 scored; rerun the same command to resume"
    monkeypatch.setattr(FakeBackend, "sample", real)
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "48 samples, 16 already scored" in res.output
    assert db_rows(
        fresh_workspace.root, "SELECT count(DISTINCT sample_id) FROM scores WHERE run_id = 'c'"
    ) == [(48,)]


@pytest.mark.parametrize(
    "query, hint",
    [
        ("SELECT * FROM sample", 'Did you mean "samples"?'),
        ("SELECT sampl_id FROM samples", 'Candidate bindings: "sample_id"'),
    ],
)
def test_sql_errors_keep_duckdbs_hints_on_one_line(query, hint, no_images):
    ws, _ = no_images
    res = runner.invoke(app, ["sql", query, "-w", str(ws)])
    assert res.exit_code == 1 and "Traceback" not in res.output
    (line,) = lines(res.output)
    assert line.startswith("error: SQL: ") and hint in line


@pytest.mark.parametrize("typo, name", [("tiyn", "tiny"), ("bsae", "base"), ("base_refer", "base-refer")])
def test_a_misspelt_model_gets_the_closest_embedded_name(typo, name, no_images):
    ws, _ = no_images
    res = runner.invoke(app, ["score", "--model", typo, "-w", str(ws)])
    assert res.exit_code == 1 and "Traceback" not in res.output
    (line,) = lines(res.output)
    assert f"did you mean --model {name}?" in line
    assert model_source("OpenGVLab/InternVL3-1B-hf") == "OpenGVLab/InternVL3-1B-hf"  # hub ids pass
    with pytest.raises(BackendError, match="did you mean --model tiny"):
        model_source("Tiny")


def test_sample_takes_the_workspace_like_every_command(tmp_path):
    res = runner.invoke(app, ["sample", "-w", str(tmp_path / "ws")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "ws" / "sample_data" / "coda" / "val" / "annotations.json").is_file()


# ---------------------------------------------------------------------------------- defect 8
def test_the_score_progress_moves_with_every_generation_batch(fresh_workspace):
    seen = []
    cfg = ScoreConfig(model="fake", n_samples=2, dataset="coda", limit=40, batch_size=8, part_size=64)
    run_score(
        fresh_workspace, cfg, backend=FakeBackend(), progress=lambda done, total: seen.append((done, total))
    )
    assert seen == [(8, 40), (16, 40), (24, 40), (32, 40), (40, 40)]  # one part, five batches


def test_ended_answers_leave_the_batch_and_the_others_do_not_change():
    """Sampling drops a row from the model's batch once it has ended; every row's tokens are those
    of the same draw with no end token at all (nothing ends, nothing leaves), cut at its end."""
    be = load_backend("tiny", device="cpu")
    reqs = [
        Request(Image.new("RGB", (320, 180), (40 * i, 90, 120)), 320, 180, "rec", f"the car {i}", "car")
        for i in range(3)
    ]
    inputs, _ = be.prepare(reqs)
    rows: list[int] = []
    hook = be.model.register_forward_pre_hook(
        lambda m, a, kw: rows.append(kw["input_ids"].shape[0]), with_kwargs=True
    )

    def first(row, t):
        return row.index(t) if t in row else None

    def draw(eos):
        rows.clear()
        gens = [torch.Generator().manual_seed(i) for i in range(3)]
        r = sample(
            be.model, inputs, 4, max_new_tokens=40, generator=gens, eos_token_ids=eos, pad_token_id=be.pad_id
        )
        return r, list(rows)

    try:
        free, free_rows = draw(())
        # the end token: one the answers write at the most different places (or never)
        answers = free.tokens.tolist()
        stop = max(set(answers[0]), key=lambda t: len({first(row, t) for row in answers}))
        ended, ended_rows = draw((stop,))
    finally:
        hook.remove()
    assert set(free_rows[1:]) == {12}  # prefill on 3 prompts, then 12 rows every step
    assert ended_rows[1:] == sorted(ended_rows[1:], reverse=True) and ended_rows[-1] < 12
    assert sum(ended_rows[1:]) == int(ended.lengths.sum()) - 12  # the model ran each answer's tokens only
    for i, n in enumerate(ended.lengths.tolist()):
        assert ended.tokens[i, :n].tolist() == free.tokens[i, :n].tolist()


def test_cpu_threads_leave_busy_cores_alone(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(hf_mod.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    try:
        torch.set_num_threads(2)
        monkeypatch.setattr(hf_mod.os, "getloadavg", lambda: (1.2, 1.0, 1.0))  # another job on a core
        assert hf_mod.cpu_threads() == 1 and torch.get_num_threads() == 1
        torch.set_num_threads(2)
        monkeypatch.setattr(hf_mod.os, "getloadavg", lambda: (0.1, 0.1, 0.1))  # idle: torch's choice
        assert hf_mod.cpu_threads() == 2 and torch.get_num_threads() == 2
        monkeypatch.setenv("OMP_NUM_THREADS", "2")  # the user's own setting wins
        monkeypatch.setattr(hf_mod.os, "getloadavg", lambda: (5.0, 5.0, 5.0))
        assert hf_mod.cpu_threads() == 2
    finally:
        torch.set_num_threads(before)


# ---------------------------------------------------------------------------------- defect 9
def test_the_embedded_sample_data_is_the_embedded_models_world(sample_workspace):
    sizes = db_rows(sample_workspace.root, "SELECT DISTINCT width, height FROM images")
    assert {tuple(s) for s in sizes} <= SYNTHETIC_SIZES
    assert synthetic_world_note("tiny", sizes) is None


@pytest.mark.skipif(not (REAL / "coco" / "mmyolo_color").is_dir(), reason=f"no real data under {REAL}")
def test_an_embedded_model_on_real_photographs_says_once_that_it_is_a_demonstration(tmp_path, monkeypatch):
    ws = str(tmp_path / "ws")
    root = REAL / "coco" / "mmyolo_color"  # mmyolo's test annotations over one real 512x288 JPEG
    assert runner.invoke(app, ["convert", "coda", "--root", str(root), "-w", ws]).exit_code == 0
    monkeypatch.setattr("curate.score.load_engine", lambda *a, **kw: FakeBackend())  # tiny's place
    args = ["score", "--model", "tiny", "-G", "2", "--part-size", "2", "--batch-size", "1", "-w", ws]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    notes = [line for line in lines(res.output) if "demonstration model" in line]
    assert len(notes) == 1 and "512x288" in notes[0] and "--model /path/to/InternVL3-1B-hf" in notes[0]
    res = runner.invoke(app, [*args[:2], "fake", *args[3:]])  # not an embedded model: no note
    assert res.exit_code == 0 and "demonstration model" not in res.output
