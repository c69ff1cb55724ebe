"""Compute to reach: the prompt visits each arm needs to reach the same driving val mIoU (issue 31).

    python -m pipelines.reproduce.reach [--work workspace/reproduce] [--out pipelines/results]
                                        [--arms curriculum,random,online]

"At the same compute" (the report's verdicts) asks who ends higher; this asks the other way round:
how much training does each arm need to get as far as the others. It reads a finished
reproduction's work folder: the grounding checkpoint's val evaluation (step 0, where every compared
run starts) and each run's kept checkpoints (the trainer keeps the last two: steps 450 and 600 at
the gate's budget), each evaluated greedily on val and cached as ``evals/<run>-step<N>-val.json``
(the gate's curve files, ``gate.checkpoint_val``). Per arm, the mean curve over the seeds every arm
has. The **target** is the lowest of the arms' final means, a level every arm reaches; an arm's
steps to reach it are where its curve first crosses it, linearly interpolated between kept points;
times the prompts per step they are prompt visits, times G sampled answers. The same per seed
(mean ± SD over the seeds that reach it). With kept points at 0, 450 and 600 only, a crossing
before step 450 is an interpolation across the whole early part of the run: the table says which.

Writes ``<out>/reach.json`` and ``<out>/reach.md``. Checkpoints live in the work folder only: a run
restored from the store (``carry``) has none and is left out, with a line saying so.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console

from core.cli_options import job_main
from pipelines.reproduce import gate
from pipelines.reproduce import run as rp
from train.checkpoint import checkpoints

ARMS = ("curriculum", "random", "online")


def steps_to_reach(curve: list[list[float]], target: float) -> float | None:
    """The first step at which ``curve`` ([[step, value]], by step) reaches ``target``, linearly
    interpolated between its points; None where it never does."""
    pts = sorted(curve)
    if pts and pts[0][1] >= target:
        return float(pts[0][0])
    for (s0, v0), (s1, v1) in zip(pts, pts[1:], strict=False):
        if v0 < target <= v1:
            return float(s0 + (target - v0) / (v1 - v0) * (s1 - s0))
    return None


def run_curve(work: Path, s: rp.Settings, name: str, start: float, kept: list[Path]) -> list[list[float]]:
    """[[step, driving val mIoU]] of run ``name``: the start, then each of its ``kept`` checkpoints
    (``train.checkpoint.checkpoints`` of its run folder), evaluated by ``gate.checkpoint_val``."""
    return [[0, start]] + [[int(c.name.split("-")[1]), gate.checkpoint_val(work, s, name, c)] for c in kept]


def mean_curve(curves: list[list[list[float]]]) -> list[list[float]]:
    """The pointwise mean of curves over the steps they all have."""
    steps = sorted(set.intersection(*(set(int(p[0]) for p in c) for c in curves)))
    by = [dict((int(p[0]), p[1]) for p in c) for c in curves]
    return [[st, float(np.mean([b[st] for b in by]))] for st in steps]


def reach(curves: dict[str, dict[int, list[list[float]]]], prompts: int, group: int) -> dict[str, Any]:
    """The record (module docstring) from ``curves`` ({arm: {seed: curve}}, the same seeds for every
    arm): per arm its mean curve, its steps, prompt visits and answers to reach the target (the
    lowest final mean), and its steps per seed."""
    means = {arm: mean_curve(list(by.values())) for arm, by in curves.items()}
    target = min(m[-1][1] for m in means.values())
    arms = {}
    for arm, by in curves.items():
        steps = steps_to_reach(means[arm], target)
        per_seed = {seed: steps_to_reach(c, target) for seed, c in by.items()}
        reached = [v for v in per_seed.values() if v is not None]
        first_kept = means[arm][1][0] if len(means[arm]) > 1 else None
        arms[arm] = {
            "curve": means[arm],
            "steps": steps,
            "prompt_visits": None if steps is None else steps * prompts,
            "answers": None if steps is None else steps * prompts * group,
            "interpolated_from_start": steps is not None and first_kept is not None and steps < first_kept,
            "per_seed": {str(k): v for k, v in per_seed.items()},
            "per_seed_mean": float(np.mean(reached)) if reached else None,
            "per_seed_sd": float(np.std(reached, ddof=1)) if len(reached) > 1 else None,
            "seeds_reaching": len(reached),
        }
    return {"target_val_driving_miou": target, "prompts_per_step": prompts, "group_size": group, "arms": arms}


def collect_curves(
    work: Path, s: rp.Settings, arms: tuple[str, ...], console: Console
) -> dict[str, dict[int, list[list[float]]]]:
    """{arm: {seed: curve}} over the seeds for which every arm has a finished run with checkpoints
    in ``work`` (only those are evaluated); what is left out is said on ``console``."""
    start = float(gate.driving_iou(work / "evals" / f"{rp.GROUNDING_RUN}-val.json")["iou"].mean())
    usable: dict[str, dict[int, list[Path]]] = {arm: {} for arm in arms}
    for arm in arms:
        for seed in sorted(set(s.seeds) | set(s.main_seeds)):
            name = f"{arm}-s{seed}"
            if not (work / "jobs" / f"{name}.json").exists():
                continue
            kept = checkpoints(work / "ws" / "runs" / name)
            if kept:
                usable[arm][seed] = kept
            else:
                console.print(f"{name}: no checkpoint in {work} (restored from the store?): left out")
    common = sorted(set.intersection(*(set(by) for by in usable.values())))
    if not common:
        raise ValueError(
            f"{work}: no seed with a finished run of every arm ({', '.join(arms)}) and its checkpoints"
        )
    return {
        arm: {seed: run_curve(work, s, f"{arm}-s{seed}", start, usable[arm][seed]) for seed in common}
        for arm in arms
    }


def markdown(r: dict[str, Any], seeds: list[int]) -> str:
    steps = [int(p[0]) for p in next(iter(r["arms"].values()))["curve"]]
    lines = [
        f"Compute to reach {100 * r['target_val_driving_miou']:.1f} driving val mIoU (the lowest final mean of "
        f"the arms), seeds {', '.join(map(str, seeds))}; {r['prompts_per_step']} prompts x G = {r['group_size']} a step",
        "",
        "| arm | " + " | ".join(f"val @{st}" for st in steps) + " | steps to reach | prompt visits | "
        "answers sampled | per seed (mean ± SD, seeds reaching) |",
        "| --- | " + " | ".join("---:" for _ in steps) + " | ---: | ---: | ---: | ---: |",
    ]
    for arm, a in r["arms"].items():
        vals = " | ".join(f"{100 * v:.1f}" for _, v in a["curve"])
        mark = " (interpolated from the start)" if a["interpolated_from_start"] else ""
        reach_s = "never" if a["steps"] is None else f"{a['steps']:.0f}{mark}"
        visits = "-" if a["prompt_visits"] is None else f"{a['prompt_visits']:,.0f}"
        answers = "-" if a["answers"] is None else f"{a['answers']:,.0f}"
        sd = "" if a["per_seed_sd"] is None else f" ± {a['per_seed_sd']:.0f}"
        per = "-" if a["per_seed_mean"] is None else f"{a['per_seed_mean']:.0f}{sd}"
        lines.append(
            f"| {arm} | {vals} | {reach_s} | {visits} | {answers} | {per} ({a['seeds_reaching']} of {len(seeds)}) |"
        )
    return "\n".join(lines) + "\n"


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    work: Annotated[Path, typer.Option(help="a finished reproduction's work folder")] = Path(
        "workspace/reproduce"
    ),
    out: Annotated[Path, typer.Option(help="where reach.json and reach.md go")] = Path("pipelines/results"),
    arms: Annotated[str, typer.Option(help="a comma list of compared arms")] = ",".join(ARMS),
) -> int:
    console = Console(stderr=True, soft_wrap=True)
    picked = tuple(a.strip() for a in arms.split(",") if a.strip())
    settings = work / "settings.json"
    if not settings.is_file():
        console.print(f"[red]{settings}: no reproduction settings (run `make reproduce` first)")
        return 2
    raw = json.loads(settings.read_text())
    s = rp.settings_from_record(raw)
    try:
        curves = collect_curves(work, s, picked, console)
    except (ValueError, FileNotFoundError) as e:
        console.print(f"[red]{e}", highlight=False)
        return 2
    record = reach(curves, s.prompts_per_step, s.group_size)
    seeds = sorted(next(iter(curves.values())))
    record["seeds"] = seeds
    out.mkdir(parents=True, exist_ok=True)
    rp._write_json(out / "reach.json", record)
    md = markdown(record, seeds)
    (out / "reach.md").write_text(md)
    console.print(md, highlight=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
