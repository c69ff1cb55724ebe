"""The vLLM engine (core/models/vllm_engine.py), run for real with the CPU build of vLLM.

The engine tests need ``.venv-vllm`` (``make vllm-env``); without it they skip, saying so, except
under CI=true, where they fail (.ci/run builds it). The plumbing tests at the end need no vLLM.

Tolerance of "equal to the transformers engine": the same token ids and texts, per-token and mean
log-probs within 1e-4 (both float32 on the CPU; seen: 7e-6).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from core.models.backend import load_backend
from core.models.protocol import BackendError, Completion, GenConfig, Request
from core.models.vllm_engine import PYTHON_ENV, VLLMBackend, _worker_devices, load_engine, worker_python
from core.rewards import parse_answer
from core.samples import SAMPLES_SQL, load_image
from curate.score import Run, ScoreConfig, ScoreError, default_run_id, run_score

REPO = Path(__file__).resolve().parents[1]
BIN = REPO / ".venv" / "bin"
TOL = 1e-4
runner = CliRunner()


def _engine_or_skip():
    try:
        worker_python()
    except BackendError as e:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must run the vLLM engine: {e}")
        pytest.skip(str(e))


@pytest.fixture(scope="module")
def engines():
    """(vLLM engine, transformers engine) on the embedded tiny model, float32 on the CPU."""
    _engine_or_skip()
    v = load_engine("vllm", "tiny", batch_size=8)
    yield v, load_backend("tiny", device="cpu", batch_size=8)
    v.close()


@pytest.fixture(scope="module")
def requests(sample_workspace):
    """Eight real samples of the embedded data (rec and ground, several datasets)."""
    with sample_workspace.connect(read_only=True) as con:
        rows = con.sql(SAMPLES_SQL, params={"dataset": None, "split": None, "task": None}).to_arrow_table()
    rows = rows.to_pylist()
    picked = [r for r in rows if r["task"] == "rec"][:4] + [r for r in rows if r["task"] == "ground"][:4]
    out = []
    for r in picked:
        image, reason = load_image(r["image_path"])
        assert reason is None
        out.append(
            Request(image, r["width"], r["height"], r["task"], r["prompt_text"], r["category"],
                    boxes=np.asarray(r["boxes"]), key=r["sample_id"])
        )  # fmt: skip
    return out


# ----------------------------------------------------------------------------------------------
# the engine against the transformers engine
@pytest.mark.slow
def test_greedy_answers_and_logprobs_equal_the_transformers_engine(engines, requests):
    v, t = engines
    gen = GenConfig(max_new_tokens=48, temperature=0)
    got, ref = v.sample(requests, 2, gen), t.sample(requests, 2, gen)
    assert [len(g) for g in got] == [2] * len(requests)
    for gv, gt in zip(got, ref, strict=True):
        assert all(isinstance(c, Completion) for c in gv)
        assert gv[0].token_ids == gv[1].token_ids  # greedy: the copies agree
        a, b = gv[0], gt[0]
        assert a.token_ids == b.token_ids and a.text == b.text and a.finished == b.finished
        assert len(set(a.token_ids)) > 3  # a sharp test: real answers, not one repeated token
        np.testing.assert_allclose(a.token_logprobs, b.token_logprobs, atol=TOL, rtol=0)
        assert abs(a.mean_logprob - b.mean_logprob) <= TOL
        assert a.input_size == b.input_size  # the same text and input size: the same scored answer
    assert (
        sum(parse_answer(g[0].text).ok for g in got) >= len(requests) // 2
    )  # the trained tiny model answers in format
    # teacher-forced log-probs of given answers (the protocol's logprobs) agree as well
    answers = [[g[0].text, "[[1, 2, 3, 4]]"] for g in ref]
    np.testing.assert_allclose(v.logprobs(requests, answers), t.logprobs(requests, answers), atol=TOL, rtol=0)


@pytest.mark.slow
def test_eight_answers_reproduce_with_the_seed_and_differ_with_another(engines, requests):
    v, _ = engines
    gen = GenConfig(max_new_tokens=48, temperature=1.0, seed=11)
    first = v.sample(requests[:4], 8, gen)
    assert [len(g) for g in first] == [8] * 4

    def ids(groups):
        return [[c.token_ids for c in g] for g in groups]

    # the same seed redraws the same answers, whatever batch a request lands in
    again = v.sample(requests[:4][::-1], 8, gen)
    assert ids(again[::-1]) == ids(first)
    alone = v.sample(requests[2:3], 8, gen)
    assert ids(alone) == ids(first[2:3])
    other = v.sample(requests[:4], 8, GenConfig(max_new_tokens=48, temperature=1.0, seed=12))
    assert ids(other) != ids(first)
    assert all(len(set(g)) > 1 for g in ids(first))  # samples, not copies
    for g in first:
        for c in g:
            assert len(c.token_logprobs) == len(c.token_ids) and all(lp <= 0 for lp in c.token_logprobs)
            assert c.mean_logprob == pytest.approx(np.mean(c.token_logprobs))


@pytest.mark.slow
def test_suppressed_tokens_never_appear(engines, requests):
    v, t = engines
    assert v.suppress_ids == t.suppress_ids and len(v.suppress_ids) >= 3  # <img>, </img>, <IMG_CONTEXT>, ...
    hot = v.sample(requests[:4], 8, GenConfig(max_new_tokens=24, temperature=2.0, seed=1))
    drawn = {tok for g in hot for c in g for tok in c.token_ids}
    assert len(drawn) > 50 and not drawn & set(v.suppress_ids)
    # sharp: ban exactly the tokens the greedy answers are made of, and they disappear
    greedy = v.sample(requests[:2], 1, GenConfig(max_new_tokens=12, temperature=0))
    banned = sorted({tok for g in greedy for tok in g[0].token_ids} - set(v.eos_ids))
    kept = v.suppress_ids
    try:
        v.suppress_ids = banned
        for temperature in (0.0, 1.0):
            out = v.sample(requests[:2], 4, GenConfig(max_new_tokens=12, temperature=temperature))
            assert not {tok for g in out for c in g for tok in c.token_ids} & set(banned)
    finally:
        v.suppress_ids = kept
    with pytest.raises(BackendError, match="temperature 0 to 2"):
        v.sample(requests[:1], 2, GenConfig(temperature=2.5))


# ----------------------------------------------------------------------------------------------
# the CLI
def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(p.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _tables(ws, run_id: str) -> dict[str, list]:
    q = {
        "rollouts": "SELECT sample_id, k, text, parsed_ok, iou, n_tokens, mean_logprob FROM rollouts "
        "WHERE run_id = ? ORDER BY sample_id, k",
        "scores": "SELECT sample_id, n_samples, iou_mean, iou_var, format_rate, p_sem, s_diff FROM scores "
        "WHERE run_id = ? ORDER BY sample_id",
    }
    with ws.connect(read_only=True) as con:
        return {k: con.execute(sql, [run_id]).fetchall() for k, sql in q.items()}


def _same(a: list[tuple], b: list[tuple]) -> None:
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(a, b, strict=True):
        for u, w in zip(x, y, strict=True):
            if isinstance(u, float) and isinstance(w, float):
                assert abs(u - w) <= TOL, (x, y)
            else:
                assert u == w, (x, y)


SCORE = ["--engine", "vllm", "--model", "tiny", "--samples", "8", "--limit", "6", "--part-size", "2",
         "--batch-size", "2"]  # fmt: skip


@pytest.mark.slow
def test_a_killed_vllm_score_resumes_to_the_same_tables(engines, fresh_workspace, sample_workspace, tmp_path):
    ws = fresh_workspace
    cfg = ScoreConfig(model="tiny", n_samples=8, limit=6, part_size=2, batch_size=2, engine="vllm")
    run_id = default_run_id(cfg, engines[0].fingerprint, engines[0].prompt_version)
    run = Run(ws, run_id)
    cmd = [str(BIN / "curate"), "score", *SCORE, "-w", str(ws.root)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    deadline, workers = time.time() + 300, []
    while proc.poll() is None and time.time() < deadline and not (run.dir.exists() and run.done_chunks()):
        workers = workers or _children(proc.pid)
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()[0]  # killed mid-run, with parts left to score
    assert len(run.done_chunks()) < 3 and workers
    proc.send_signal(signal.SIGKILL)  # the scorer only: its vLLM worker must notice and go
    proc.communicate()
    t0 = time.time()
    while any(_alive(w) for w in workers) and time.time() - t0 < 20:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers), "the vLLM worker outlived its killed parent"

    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    said = " ".join(res.stdout.split())
    assert f"run {run_id}: 6 samples" in said and "already scored" in said and " 0 already" not in said
    # the uninterrupted run of the same engine, in this process
    dst = tmp_path / "reference"
    dst.mkdir()
    shutil.copy2(sample_workspace.db_path, dst / "curate.duckdb")
    from core.workspace import Workspace

    ref = Workspace(dst)
    assert run_score(ref, cfg, backend=engines[0]).run_id == run_id
    got, want = _tables(ws, run_id), _tables(ref, run_id)
    assert len(got["rollouts"]) == 6 * 8
    _same(got["rollouts"], want["rollouts"])
    _same(got["scores"], want["scores"])


def _one_line(res, *needles: str) -> str:
    out = res.output.strip()
    assert res.exit_code != 0 and "Traceback" not in out, out
    err = out.splitlines()[-1]
    assert err.startswith("error:") and len(out.splitlines()) == 1, out
    for n in needles:
        assert n in err, err
    return err


def test_a_bad_model_path_is_one_line(tmp_path, sample_workspace):
    from curate.cli import app
    from train.cli import app as train_app

    ws = ["-w", str(tmp_path)]
    _one_line(runner.invoke(app, ["score", "--engine", "vllm", "--model", "/no/such/ckpt", *ws]), "not found")
    evaluate = [
        "eval",
        "--engine",
        "vllm",
        "--model",
        "./nope",
        "--dataset",
        "coda",
        "-w",
        str(sample_workspace.root),
    ]
    _one_line(runner.invoke(train_app, evaluate), "model folder not found: ./nope")
    (tmp_path / "empty").mkdir()
    _one_line(
        runner.invoke(app, ["score", "--engine", "vllm", "--model", str(tmp_path / "empty"), *ws]),
        "config.json",
    )
    _one_line(
        runner.invoke(app, ["score", "--engine", "vllm", "--model", "fake", *ws]), "--engine transformers"
    )
    _one_line(runner.invoke(app, ["score", "--engine", "vlm", *ws]), "transformers or vllm")


@pytest.mark.slow
def test_weights_vllm_cannot_load_are_one_line_from_the_worker(tmp_path):
    _engine_or_skip()
    from core.models.backend import EMBEDDED_TINY
    from curate.cli import app

    bad = tmp_path / "bad"
    shutil.copytree(EMBEDDED_TINY, bad)
    (bad / "model.safetensors").write_bytes(b"not a safetensors file")
    res = runner.invoke(app, ["score", "--engine", "vllm", "--model", str(bad), "-w", str(tmp_path / "ws")])
    _one_line(res, "vLLM")


def test_without_the_vllm_environment_it_says_how_to_install(tmp_path, monkeypatch):
    from curate.cli import app

    monkeypatch.setenv(PYTHON_ENV, str(tmp_path / "no-python"))
    _one_line(
        runner.invoke(app, ["score", "--engine", "vllm", "--model", "tiny", "-w", str(tmp_path)]),
        "make vllm-env",
    )
    with pytest.raises(BackendError, match="make vllm-env"):
        VLLMBackend(REPO / "core" / "models" / "tiny")


# ----------------------------------------------------------------------------------------------
# plumbing (no vLLM needed)
def test_run_ids_keep_the_transformers_engine_and_separate_vllm():
    base = ScoreConfig(model="tiny")
    assert base.run_key("f", "p") == {**ScoreConfig(model="tiny", engine="transformers").run_key("f", "p")}
    assert "engine" not in base.run_key("f", "p")  # run ids from before the engine option still resume
    assert default_run_id(base, "f", "p") != default_run_id(
        ScoreConfig(model="tiny", engine="vllm"), "f", "p"
    )
    with pytest.raises(ValueError, match="tensor-parallel-size"):
        ScoreConfig(tensor_parallel_size=2)
    with pytest.raises(BackendError, match="tensor-parallel-size"):
        load_engine("transformers", "fake", tensor_parallel_size=2)


def test_a_run_resumes_only_with_the_engine_it_started_with(fresh_workspace):
    from core.models.fake import FakeBackend
    from core.workspace import now
    from curate.score import _write_meta

    started = ScoreConfig(model="fake", engine="vllm", run_id="mixed", limit=4)
    _write_meta(Run(fresh_workspace, "mixed"), started, FakeBackend(), now())  # a run killed early
    with pytest.raises(ScoreError, match="--engine vllm"):
        run_score(fresh_workspace, ScoreConfig(model="fake", run_id="mixed", limit=4), backend=FakeBackend())


def test_each_rank_under_torchrun_gets_its_own_gpus(monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1,2,3,4,5,6,7")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert _worker_devices(2) == "2,3"
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert _worker_devices(2) == "6,7"
    assert _worker_devices(1) == "3"
    with pytest.raises(BackendError, match="--nproc_per_node 2"):
        _worker_devices(3)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    assert _worker_devices(2) is None  # one process: vLLM sees what it sees
