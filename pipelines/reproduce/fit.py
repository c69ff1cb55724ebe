"""Does a gate arm learn its train prompts, or the task? Where a gate that is not met says whether
more driving data of the same kind is the lever.

    python -m pipelines.reproduce.fit --gate pipelines/results/<gate>/gate.json [--work workspace/<gate>]

A gate's curves say whether more steps would help an arm (``gate.val_curve``); this says whether
more data would. For each arm of the gate (its fresh seeds) whose models are in the gate's work
folder, and for the start (the grounding checkpoint), a greedy evaluation on the driving train
samples, the pool random mixing draws from (cached in ``<work>/evals/<run>-train.json``), gives the
arm's **train gain** beside its **val gain**, both by the gate's ``paired_gain``. The rule
(``verdict``), fixed with its tests before its first run:

- gap = train gain - val gain; its SE = the root of the sum of the two SEs squared (the train and val
  samples are disjoint; the seeds are shared, which makes that SE larger than the gap's, not smaller);
- an arm **learns its prompts beyond the task** when gap > ``Z`` SE: what it gains on the samples it
  saw does not carry to new ones, so more driving train samples of the same kind are a lever;
- otherwise it gains on new samples about what it gains on the ones it trained on: more of the same
  data is not the lever that would lift it.

Writes ``fit.json``, ``fit.md`` and ``fit.png`` beside the gate record. An arm restored from a store
has no model in the work folder: it is listed as skipped, with why.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console

from core.cli_options import job_main
from core.models.backend import load_backend
from core.workspace import Workspace, write_file_atomic
from pipelines.reproduce import run as rp
from pipelines.reproduce.gate import Z, _stack, candidate_name, driving_iou, paired_gain, sft_sigma
from pipelines.reproduce.report import plt

START = "start"


def verdict(
    start_train: np.ndarray, runs_train: np.ndarray, start_val: np.ndarray, runs_val: np.ndarray, z: float = Z
) -> dict[str, Any]:
    """One arm's fit: its train and val gains (``paired_gain``: [seeds, samples] runs against the
    start's samples), the gap between them, the gap's SE and whether it exceeds ``z`` of them."""
    train_gain, train_se = paired_gain(start_train, runs_train)
    val_gain, val_se = paired_gain(start_val, runs_val)
    gap, gap_se = train_gain - val_gain, math.hypot(train_se, val_se)
    return {
        "train_gain": train_gain,
        "train_se": train_se,
        "val_gain": val_gain,
        "val_se": val_se,
        "gap": gap,
        "gap_se": gap_se,
        "seeds": int(np.asarray(runs_train).shape[0]),
        "learns_prompts_beyond_task": bool(gap > z * gap_se),
    }


def arm_runs(record: dict[str, Any], seeds: list[int]) -> dict[str, list[str]]:
    """{"grpo" | "sft": the run names of that gate arm}: the budget's knobs on each of ``seeds``, named
    as ``gate.grpo_job`` and ``gate.sft_job`` name them."""
    b = record["budget"]
    knobs = {
        "grpo": {k: b[k] for k in ("lr", "temperature", "beta")},
        "sft": {"sft_lr": b["sft_lr"]} | sft_sigma(b),
    }
    return {kind: [candidate_name(kind, k, seed) for seed in seeds] for kind, k in knobs.items()}


def train_eval(work: Path, s: rp.Settings, name: str, model: Path) -> str:
    """``model``'s greedy evaluation on the driving train samples, cached in
    ``evals/<name>-train.json``."""
    path = work / "evals" / f"{name}-train.json"
    if not path.exists():
        backend = load_backend(str(model), batch_size=s.eval_batch)
        rp._evaluate(backend, Workspace(work / "ws"), s, "train", path)
    return str(path)


def fit(work: Path, gate_record: Path, console: Console) -> dict[str, Any] | None:
    """The fit record of the gate at ``gate_record`` trained in ``work`` (module docstring), or None
    where no arm has its models there (said on ``console``)."""
    record = json.loads(Path(gate_record).read_text())
    settings = json.loads((work / "gate-settings.json").read_text())["settings"]
    s = rp.Settings(**settings)
    runs = work / "ws" / "runs"
    arms = arm_runs(record, list(s.seeds))
    missing = {k: [n for n in names if not (runs / n / "model").is_dir()] for k, names in arms.items()}
    if all(missing.values()):
        console.print(f"[red]{work}: no gate arm has its models here (restored from a store?)")
        return None
    start_train = driving_iou(train_eval(work, s, START, rp.grounding_model(work)))
    start_val = driving_iou(work / "evals" / "start-val.json")
    out: dict[str, Any] = {
        "gate": str(gate_record),
        "model": record["model"],
        "n_train_driving": start_train.height,
        "n_val_driving": start_val.height,
        "start_train_driving_miou": float(start_train["iou"].mean()),
        "start_val_driving_miou": float(start_val["iou"].mean()),
        "rule": {"z": Z, "gap_se": "hypot(train SE, val SE)"},
        "arms": {},
    }
    for kind, names in arms.items():
        if missing[kind]:
            out["arms"][kind] = {"skipped": f"no model in {runs} for {', '.join(missing[kind])}"}
            continue
        train = _stack(start_train, [train_eval(work, s, n, runs / n / "model") for n in names])
        val = _stack(start_val, [str(work / "evals" / f"{n}-val.json") for n in names])
        out["arms"][kind] = verdict(
            start_train["iou"].to_numpy(), train, start_val["iou"].to_numpy(), val
        ) | {
            "runs": names,
            "train_driving_miou": float(train.mean()),
            "val_driving_miou": float(val.mean()),
        }
    return out


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def markdown(r: dict[str, Any]) -> str:
    lines = [
        f"Fit of `{r['gate']}`: each arm's gain on the driving train samples it trained on "
        f"({r['n_train_driving']}) beside its gain on driving val ({r['n_val_driving']}), greedy, points; "
        f"it learns its prompts beyond the task when the gap is > {r['rule']['z']:g} SE",
        "",
        "| arm | seeds | train mIoU | train gain | SE | val mIoU | val gain | SE | gap | SE | beyond the task |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
        f"| start (grounding checkpoint) | | {100 * r['start_train_driving_miou']:.1f} | | | "
        f"{100 * r['start_val_driving_miou']:.1f} | | | | | |",
    ]
    for kind, a in r["arms"].items():
        if "skipped" in a:
            lines.append(f"| {kind.upper()} | skipped: {a['skipped']} | | | | | | | | | |")
            continue
        lines.append(
            f"| {kind.upper()} | {a['seeds']} | {100 * a['train_driving_miou']:.1f} | {_pts(a['train_gain'])} | "
            f"{100 * a['train_se']:.1f} | {100 * a['val_driving_miou']:.1f} | {_pts(a['val_gain'])} | "
            f"{100 * a['val_se']:.1f} | {_pts(a['gap'])} | {100 * a['gap_se']:.1f} | "
            f"{'yes' if a['learns_prompts_beyond_task'] else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def plot(r: dict[str, Any], path: Path) -> Path:
    """``fit.png``: each evaluated arm's train and val gain, with ±1 SE."""
    arms = {k: a for k, a in r["arms"].items() if "skipped" not in a}
    fig, ax = plt.subplots(figsize=(5, 3.5))
    x = np.arange(len(arms))
    for i, (side, colour) in enumerate((("train", "tab:blue"), ("val", "tab:orange"))):
        ys = [100 * a[f"{side}_gain"] for a in arms.values()]
        es = [100 * a[f"{side}_se"] for a in arms.values()]
        ax.bar(x + (i - 0.5) * 0.38, ys, 0.38, yerr=es, capsize=3, color=colour, label=f"{side} (driving)")
    ax.set_xticks(x, [k.upper() for k in arms])
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("gain over the start, mIoU points")
    ax.set_title("Gain on the samples trained on, and on new ones", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    gate: Annotated[Path, typer.Option(help="the gate record (gate.json) whose arms to judge")],
    work: Annotated[
        Path | None,
        typer.Option(help="the gate's work folder (default workspace/<the record's folder name>)"),
    ] = None,
) -> int:
    console = Console(stderr=True)
    work = work or Path("workspace") / gate.parent.name
    for p, what in ((gate, "gate record"), (work / "gate-settings.json", "gate work folder")):
        if not p.is_file():
            console.print(f"[red]{p}: not found (the {what})", highlight=False)
            return 2
    r = fit(work, gate, console)
    if r is None:
        return 1
    rp._write_json(gate.parent / "fit.json", r)
    write_file_atomic(gate.parent / "fit.md", markdown(r))
    plot(r, gate.parent / "fit.png")
    console.print(markdown(r), highlight=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
