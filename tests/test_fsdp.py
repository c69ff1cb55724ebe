"""FSDP2 through accelerate's FSDP plugin, for real: two gloo processes on the CPU under
`accelerate launch --config_file configs/accelerate/fsdp.yaml`, against one process.

Tolerances (the two runs differ only in the order of float sums: a slice of the batch per process,
the reduce-scatter, and the vision tower run inside the root forward): GRPO trains on the same
answers (rewards equal to 1e-9), loss and grad norm agree to 1e-4 relative and every parameter to
1e-6 (seen: 2.4e-7, against 2.4e-4 moved from the start); 1e-4 with activation checkpointing
(seen 2e-5). SFT at lr 1e-3: parameters to 1e-4 (seen:
3e-5 against 2.5e-3 moved; Adam turns float noise in gradients near 0 into updates of up to lr).
A resumed run equals the uninterrupted one exactly (same processes, same sums). SFT is also run
under the DDP config (new: before, `train sft` had no multi-process path).
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

import data_schemas as ds
from core.models.backend import load_backend
from train.checkpoint import STATE, load_checkpoint
from train.cli import app
from train.data import from_workspace
from train.metrics import TIME_KEYS

ROOT = Path(__file__).resolve().parents[1]
FSDP_CONFIG = ROOT / "configs" / "accelerate" / "fsdp.yaml"
runner = CliRunner()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(*args: str, config: Path = FSDP_CONFIG) -> list[str]:
    """Two gloo processes under the shipped FSDP config (mixed precision off: float32 on the CPU)."""
    return [
        sys.executable,
        "-m",
        "accelerate.commands.launch",
        "--config_file",
        str(config),
        "--num_processes",
        "2",
        "--mixed_precision",
        "no",
        "--main_process_port",
        str(_free_port()),
        "-m",
        "train.cli",
        *args,
    ]


ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def grpo_args(ws: Path, manifest: Path, run_id: str, *extra: str) -> list[str]:
    return [
        "run",
        "--manifest",
        str(manifest),
        "--model",
        "tiny",
        "-w",
        str(ws),
        "--run-id",
        run_id,
        "--max-steps",
        "3",
        "--batch-size",
        "16",
        "--micro-batch-size",
        "8",
        "--group-size",
        "4",
        "--max-new-tokens",
        "32",
        "--lr",
        "1e-4",
        "--checkpoint-every",
        "1",
        "--grad-var-every",
        "0",
        "--no-progress",
        *extra,
    ]


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(folder / "model.safetensors")


def max_diff(a: dict, b: dict) -> float:
    assert set(a) == set(b)
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def loads_with_auto_classes(folder: Path) -> dict[str, torch.Tensor]:
    from transformers import AutoModelForImageTextToText, AutoProcessor

    AutoProcessor.from_pretrained(folder)
    return AutoModelForImageTextToText.from_pretrained(folder).state_dict()


@pytest.fixture(scope="module")
def manifest(sample_workspace, tmp_path_factory) -> Path:
    rows = from_workspace(sample_workspace, "refcoco", "train")[:12]
    path = tmp_path_factory.mktemp("fsdp-manifest") / "m.parquet"
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST), path)
    return path


@pytest.fixture(scope="module")
def grpo_runs(manifest, tmp_path_factory):
    """The same 3 GRPO steps in one process and in two FSDP processes."""
    ws = tmp_path_factory.mktemp("fsdp-grpo")
    res = runner.invoke(app, grpo_args(ws, manifest, "one"))
    assert res.exit_code == 0, res.output
    run(launch(*grpo_args(ws, manifest, "fsdp")))
    return ws


# ----------------------------------------------------------------------------------------------
# GRPO
@pytest.mark.slow
def test_fsdp_grpo_matches_one_process_and_writes_an_ordinary_model_folder(grpo_runs):
    one, two = grpo_runs / "runs" / "one", grpo_runs / "runs" / "fsdp"
    a, b = metrics(one), metrics(two)
    assert [r["step"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a, b, strict=True):
        for key in ("reward", "iou", "format", "zero_spread", "completion_len"):
            assert ra[key] == pytest.approx(rb[key], abs=1e-9), key
        for key in ("loss", "grad_norm", "kl"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-4, abs=1e-9), key
    assert any(r["grad_norm"] > 0 for r in a)  # it did learn something
    # the checkpoints are sharded (torch.distributed.checkpoint under state/), not a model folder
    ckpt = two / "checkpoints" / "step-000003"
    assert json.loads((ckpt / STATE).read_text())["sharded"] is True
    assert (ckpt / "state").is_dir() and not (ckpt / "model").exists()
    # the final folder is one ordinary Hugging Face folder, and holds the one-process weights
    start = load_backend("tiny").model.state_dict()
    fsdp = loads_with_auto_classes(two / "model")
    single = loads_with_auto_classes(one / "model")
    moved = max_diff({k: single[k] for k in start}, start)
    assert moved > 1e-5, moved
    assert max_diff(fsdp, single) < 1e-6
    assert max_diff(weights(two / "model"), weights(one / "model")) < 1e-6


@pytest.mark.slow
def test_fsdp_with_activation_checkpointing_trains_alike(grpo_runs, manifest, tmp_path):
    # each block recomputed in the backward; the policy pass then runs without a KV cache
    # (distributed.policy_logprobs): a recomputed block would append to the cache twice
    text = FSDP_CONFIG.read_text()
    assert "fsdp_activation_checkpointing: false" in text
    config = tmp_path / "fsdp-ac.yaml"
    config.write_text(
        text.replace("fsdp_activation_checkpointing: false", "fsdp_activation_checkpointing: true")
    )
    run(launch(*grpo_args(grpo_runs, manifest, "ac"), config=config))
    one, ac = grpo_runs / "runs" / "one", grpo_runs / "runs" / "ac"
    for ra, rb in zip(metrics(one), metrics(ac), strict=True):
        assert ra["reward"] == pytest.approx(rb["reward"], abs=1e-9)
        for key in ("loss", "grad_norm"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-4, abs=1e-9), key
    # seen 2e-5: the last step's gradient is ~5e-6, where Adam scales float noise up to lr
    assert max_diff(weights(ac / "model"), weights(one / "model")) < 1e-4


@pytest.mark.slow
def test_kill_9_of_the_fsdp_launcher_then_resume_ends_with_the_uninterrupted_weights(grpo_runs, manifest):
    ws = grpo_runs
    cut = ws / "runs" / "cut"
    proc = subprocess.Popen(
        launch(*grpo_args(ws, manifest, "cut")),
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # the launcher and its two workers: one group, killed together
    )
    deadline = time.time() + 400
    while not (cut / "checkpoints" / "step-000001" / STATE).is_file() and time.time() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(0.02)
    time.sleep(random.Random(0).uniform(0.0, 0.5))  # mid step 2 (its rollout, loss or save)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    assert not (cut / "model").exists()
    assert 1 <= len(metrics(cut)) < 3
    res = run(launch(*grpo_args(ws, manifest, "cut", "--resume")))
    assert "resumed cut from step-00000" in res.stdout
    whole = ws / "runs" / "fsdp"
    assert [r["step"] for r in metrics(cut)] == [1, 2, 3]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]  # noqa: E731
    assert strip(metrics(cut)) == strip(metrics(whole))
    a, b = weights(cut / "model"), weights(whole / "model")
    assert all(torch.equal(a[k], b[k]) for k in a), max_diff(a, b)


def test_a_sharded_checkpoint_is_refused_without_fsdp_in_one_line(tmp_path):
    class OneProcess:  # what load_checkpoint reads of an accelerator
        num_processes = 1
        process_index = 0
        distributed_type = "NO"

    (tmp_path / STATE).write_text(json.dumps({"step": 2, "world_size": 1, "sharded": True, "sampler": {}}))
    with pytest.raises(ValueError, match="sharded \\(FSDP\\): resume it under the accelerate config"):
        load_checkpoint(OneProcess(), tmp_path, None, None, "cpu")


# ----------------------------------------------------------------------------------------------
# SFT
@pytest.mark.slow
@pytest.mark.parametrize("config", ["fsdp", "ddp"])
def test_sharded_sft_matches_one_process_and_loads_with_auto_classes(config, manifest, tmp_path):
    args = ["sft", "--manifest", str(manifest), "--model", "tiny", "-w", str(tmp_path)]
    args += ["--steps", "3", "--batch-size", "4", "--lr", "1e-3"]
    res = runner.invoke(app, [*args, "--run-id", "one"])
    assert res.exit_code == 0, res.output
    proc = run(launch(*args, "--run-id", config, config=FSDP_CONFIG.with_name(f"{config}.yaml")))
    assert proc.stdout.count("saved") == 1  # process 0 reports
    root = tmp_path / "runs" / "sft"
    a, b = metrics(root / "one"), metrics(root / config)
    for ra, rb in zip(a, b, strict=True):
        assert ra["tokens"] == rb["tokens"]  # the same rows, split over the processes
        for key in ("loss", "grad_norm"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-4), key
    start = load_backend("tiny").model.state_dict()
    single, many = (
        loads_with_auto_classes(root / "one" / "model"),
        loads_with_auto_classes(root / config / "model"),
    )
    assert max_diff({k: single[k] for k in start}, start) > 1e-3
    assert max_diff(many, single) < 1e-4


def test_sft_under_several_processes_needs_a_run_id_in_one_line(manifest, tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")  # as a launcher sets it: each process would name its own run
    res = runner.invoke(app, ["sft", "--manifest", str(manifest), "--model", "tiny", "-w", str(tmp_path)])
    assert res.exit_code == 1 and res.output.startswith("error:") and res.output.count("\n") == 1, res.output
    assert "--run-id" in res.output and not (tmp_path / "runs").exists()
