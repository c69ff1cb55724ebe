"""The base-model build's record (``build.json``): its checkpoints, its segments and the command
that replays them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

from core.workspace import write_file_atomic

REPO = Path(__file__).resolve().parents[2]
DEFAULT_COOLDOWN = 0.15  # the share of a segment's steps the lr cools down over, unless it says


# ----------------------------------------------------------------------------------------------
# checkpoints
def save(backend, path: Path, state: dict, opt=None, dtype=None, head=None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model = backend.model
    if dtype is not None:
        sd = {k: v.to(dtype) if v.is_floating_point() else v for k, v in model.state_dict().items()}
        model.save_pretrained(tmp, state_dict=sd, safe_serialization=True)
    else:
        model.save_pretrained(tmp, safe_serialization=True)
    backend.processor.save_pretrained(tmp)
    model.generation_config.save_pretrained(tmp)
    if opt is not None:
        extra = {"opt": opt.state_dict(), "torch_rng": torch.get_rng_state()}
        if head is not None:
            extra["aux_head"] = head.state_dict()
        torch.save(extra, tmp / "optimizer.pt")
    write_file_atomic(tmp / "build.json", json.dumps(state, indent=1) + "\n")
    old = path.with_name(path.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if path.exists():
        path.rename(old)
    tmp.rename(path)
    shutil.rmtree(old, ignore_errors=True)


# what ``build`` writes into build.json; any other key of a record it resumes from is carried over
RECORD_KEYS = frozenset(
    {"command", "segments", "config", "world_seeds", "heldout_seed", "parameters", "step", "best"}
    | {"curve", "seconds", "latest_step"}
)


def _in_repo(path: str | Path) -> str | None:
    """``path`` relative to the repository, None outside it (a machine path never goes into build.json)."""
    try:
        return Path(path).resolve().relative_to(REPO).as_posix()
    except ValueError:
        return None


def work_label(work: str | Path, start: int) -> str:
    """How the record names a segment's work folder: as given when it lies in the repository,
    else the default's name."""
    return _in_repo(work) or ("build/base" if start == 0 else f"build/base-from-{start}")


def continued(
    record: dict, start: int, steps: int, fresh_optimizer: bool, work: str, cooldown: float
) -> list[dict]:
    """The build's segments once it resumes ``record`` at ``start`` towards ``steps``.

    An exact resume (the checkpoint's optimizer, the same target) continues the last segment; a
    fresh optimizer (resuming the committed folder: a work folder without a checkpoint) or a new
    step target starts a new one, so the record says how the weights came to be, e.g. 4,000 steps,
    then on to 9,000 from them with a fresh optimizer re-warmed over ``resume_warmup`` steps.
    ``work``: the new segment's work folder as the record names it (``work_label``); ``cooldown``:
    the running segment's cool-down share (a segment without one ran at the default).
    """
    segments = [dict(sg) for sg in record.get("segments") or []] or [
        {"from_step": 0, "steps": record["config"]["steps"], "optimizer": "fresh", "work": "build/base"}
    ]
    if fresh_optimizer:
        segments.append(
            {
                "from_step": start,
                "steps": steps,
                "optimizer": "fresh, re-warmed",
                "work": work,
            }
        )
    elif segments[-1]["steps"] != steps:
        segments.append(
            {"from_step": start, "steps": steps, "optimizer": "restored", "work": segments[-1]["work"]}
        )
    return with_cooldown(segments, cooldown)


def with_cooldown(segments: list[dict], cooldown: float) -> list[dict]:
    """The running (last) segment records a cool-down share other than the default."""
    if cooldown != DEFAULT_COOLDOWN:
        segments[-1]["cooldown"] = cooldown
    else:
        segments[-1].pop("cooldown", None)
    return segments


def segment_command(segment: dict, seed: int, until: int | None = None, model: str = "") -> str:
    """The command that runs one segment (the first from the seed, a continuation in its own work).
    ``until``: the step the next segment starts from; a rebuild stops there (``--stop``), since the
    steps after it never reach the kept weights. ``model``: the flags that name another model than
    base (``model_flags``)."""
    cmd = f"python -m pipelines.base_model.build{model} --steps {segment['steps']} --seed {seed}"
    if segment["from_step"] == 0:
        cmd += " --from-seed"
    if until is not None and until < segment["steps"]:
        cmd += f" --stop {until}"
    if "cooldown" in segment:
        cmd += f" --cooldown {segment['cooldown']}"
    return cmd if segment["work"] == "build/base" else f"{cmd} --work {segment['work']}"


def rebuild_command(segments: list[dict], seed: int, model: str = "") -> str:
    """The commands that rebuild the kept weights from the seed, one per segment, joined by ``&&``."""
    untils = [sg["from_step"] for sg in segments[1:]] + [None]
    return " && ".join(segment_command(sg, seed, u, model) for sg, u in zip(segments, untils, strict=True))


def out_label(out: str | Path) -> str:
    """The model folder as the record names it: relative to the repository, else its name."""
    return _in_repo(out) or Path(out).name
