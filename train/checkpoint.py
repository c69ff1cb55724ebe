"""`train run`'s checkpoints: ``<run>/checkpoints/step-N/`` with the model (safetensors),
processor, optimizer, step, sampler state, each process's RNG and any rollout batch still in use;
written to a temporary folder renamed into place, the oldest beyond ``keep`` removed. Under FSDP
the model and optimizer are accelerate's sharded ``state/`` instead (torch.distributed.checkpoint,
every process its shards; train/distributed.py). Also the seeding and RNG state of a run."""

from __future__ import annotations

import base64
import json
import os
import random
import shutil
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

from train import distributed

STATE = "trainer_state.json"


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Python's, numpy's, torch's (and CUDA's) global RNG state as JSON-able data."""
    py = random.getstate()
    d = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [x.tolist() if isinstance(x, np.ndarray) else x for x in np.random.get_state()],
        "torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
    }
    if torch.cuda.is_available():
        d["cuda"] = base64.b64encode(torch.cuda.get_rng_state().numpy().tobytes()).decode()
    return d


def set_rng_state(d: dict) -> None:
    random.setstate((d["python"][0], tuple(d["python"][1]), d["python"][2]))
    kind, keys, pos, has_gauss, cached = d["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.frombuffer(bytearray(base64.b64decode(d["torch"])), dtype=torch.uint8))
    if "cuda" in d and torch.cuda.is_available():
        torch.cuda.set_rng_state(torch.frombuffer(bytearray(base64.b64decode(d["cuda"])), dtype=torch.uint8))


def checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoints, oldest first (a folder is complete once its state file exists)."""
    return step_folders(run_dir / "checkpoints", lambda p: p.is_dir() and (p / STATE).is_file())


def step_folders(root: Path, complete: Callable[[Path], bool]) -> list[Path]:
    """The ``step-<N>`` folders under ``root`` that ``complete`` accepts, oldest first (none where
    ``root`` is missing): a run's checkpoints, or ``train sft``'s snapshots."""
    # exactly step-<digits>: a step-N.tmp folder left by a kill between its state file and the
    # rename is not a checkpoint (and its name does not parse as a step)
    found = [
        p for p in (root.glob("step-*") if root.is_dir() else []) if p.name[5:].isdigit() and complete(p)
    ]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def save_checkpoint(
    acc, run_dir: Path, step: int, model, processor, opt, sampler, buffer: list[dict] | None, keep: int
) -> Path:
    """Model (safetensors), processor, optimizer, step, sampler and every process's RNG and rollout
    buffer (``RolloutBatch.state()`` each), written to a temporary folder that is renamed into
    place: a crash mid-save leaves the previous checkpoint as the latest."""
    final = run_dir / "checkpoints" / f"step-{step:06d}"
    tmp = final.with_name(final.name + ".tmp")
    if acc.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    acc.wait_for_everyone()
    rank = acc.process_index
    (tmp / f"rng-{rank}.json").write_text(json.dumps(rng_state()))
    if buffer is not None:
        torch.save(buffer, tmp / f"buffer-{rank}.pt")
    acc.wait_for_everyone()
    sharded = distributed.is_fsdp(acc)
    if sharded:
        distributed.save_state(acc, tmp)  # every process writes its shards
    if acc.is_main_process:
        if not sharded:
            acc.unwrap_model(model).save_pretrained(tmp / "model", safe_serialization=True)
            processor.save_pretrained(tmp / "model")
            torch.save(opt.state_dict(), tmp / "optimizer.pt")
        state = {
            "step": step,
            "sampler": sampler.state(),
            "world_size": acc.num_processes,
            "saved_at": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        if sharded:
            state["sharded"] = True
        (tmp / STATE).write_text(json.dumps(state))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        for old in checkpoints(run_dir)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    acc.wait_for_everyone()
    return final


def load_checkpoint(acc, ckpt: Path, opt, sampler, device) -> tuple[int, list[dict] | None]:
    """Restore the optimizer (under FSDP: the model's and optimizer's shards), sampler and this
    process's RNG; (step, its rollout buffer's states or None)."""
    state = json.loads((ckpt / STATE).read_text())
    if state["world_size"] != acc.num_processes:
        raise ValueError(
            f"{ckpt} was written by {state['world_size']} processes; resume it with as many "
            f"(this run has {acc.num_processes})"
        )
    sharded = distributed.is_fsdp(acc)
    if bool(state.get("sharded")) != sharded:
        how = "sharded (FSDP)" if state.get("sharded") else "unsharded (DDP or one process)"
        raise ValueError(f"{ckpt} is {how}: resume it under the accelerate config that wrote it")
    if sharded:
        distributed.load_state(acc, ckpt)  # before the RNG below: accelerate restores its own too
    else:
        opt.load_state_dict(torch.load(ckpt / "optimizer.pt", map_location=device, weights_only=True))
    sampler.load_state(state["sampler"])
    set_rng_state(json.loads((ckpt / f"rng-{acc.process_index}.json").read_text()))
    buf_path = ckpt / f"buffer-{acc.process_index}.pt"
    buffer = torch.load(buf_path, map_location=device, weights_only=True) if buf_path.is_file() else None
    return int(state["step"]), buffer


def start_run_files(run_dir: Path, config: str, curriculum: dict, resumed_at: int | None) -> None:
    """A run's config.toml and curriculum.json; metrics.jsonl emptied, or on a resume cut back to
    the checkpoint's step (the lines after it are trained again)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(config)
    (run_dir / "curriculum.json").write_text(json.dumps(curriculum, indent=2, default=str))
    path = run_dir / "metrics.jsonl"
    lines = path.read_text().splitlines() if resumed_at is not None and path.exists() else []
    kept = [x for x in lines if x.strip() and json.loads(x)["step"] <= resumed_at]
    path.write_text("".join(x + "\n" for x in kept))


def save_final(acc, model, processor, folder: Path) -> None:
    """The final policy as a normal model folder (safetensors and processor), written by process 0;
    every process calls it (under FSDP the shards are gathered first)."""
    if distributed.is_fsdp(acc):
        distributed.save_full_model(acc, model, processor, folder)
        return
    if not acc.is_main_process:
        return
    shutil.rmtree(folder, ignore_errors=True)
    acc.unwrap_model(model).save_pretrained(folder, safe_serialization=True)
    processor.save_pretrained(folder)


def find_resumable(runs_dir: str | Path, run_id: str | None) -> Path:
    """The run to resume: ``run_id``'s folder, or the most recent run with a checkpoint."""
    root = Path(runs_dir)
    if run_id is not None:
        run = root / run_id
        if not checkpoints(run):
            raise ValueError(f"run {run_id} has no checkpoint to resume from ({run})")
        return run
    runs = (
        [p for p in root.glob("*") if (p / "config.toml").is_file() and checkpoints(p)]
        if root.is_dir()
        else []
    )
    if not runs:
        raise ValueError(f"no run with a checkpoint under {root} to resume")
    return max(runs, key=lambda p: (checkpoints(p)[-1] / STATE).stat().st_mtime)
