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

With ``--pools 0.25,0.5`` it also asks how much data the SFT arm would need: the arm's SFT run of
one seed (``--pool-seed``, default the gate's first) trained again, at the same budget, on each
fraction of the pool (each dataset's samples drawn with ``rp.POOL_SEED``), evaluated on val; the
val gain against log2 of the pool's size, with the full pool's run of that seed, fitted by least
squares (``pool_curve``), gives the gain per doubling and the pool size where the line reaches the
gate's ``MIN_GAIN`` (beyond the pool: an extrapolation, said so).

A share above 1 (``--pools 0.25,0.5,2,4``) tests that extrapolation: a benchmark like the gate's
with that many times its driving train images (``larger_pool``; the generator's seed streams keep
every other split's samples the gate's, which is checked, so the run is evaluated on the gate's own
val samples), the same SFT run trained on its driving train samples. The rule (``beyond``), fixed
with its tests before its first run: the line fitted on the shares up to 1 predicts each larger
pool's val gain; the point is **on the line** when it lies within ``Z_LINE`` of its SE of that
prediction, **below** (the gain grows more slowly than the line, or not at all) or **above** it
otherwise; and it **reaches the gate's bar** (for one seed) when its gain is >= ``MIN_GAIN`` and
more than ``Z`` SE. The record keeps the line of the pool's own points as its curve, and gives the
line of every point beside it.

Writes ``fit.json``, ``fit.md`` and ``fit.png`` beside the gate record. An arm restored from a store
has no model in the work folder: it is listed as skipped, with why.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
import typer
from rich.console import Console

from core.cli_options import job_main
from core.models.backend import load_backend
from core.workspace import Workspace, write_file_atomic
from pipelines.reproduce import data as repro_data
from pipelines.reproduce import run as rp
from pipelines.reproduce.gate import (
    MIN_GAIN,
    RANDOM_PLAN,
    Z,
    _stack,
    candidate_name,
    driving_iou,
    paired_gain,
    sft_job,
    sft_sigma,
)
from pipelines.reproduce.report import plt

START = "start"
Z_LINE = 2.0  # a larger pool's point is on the line within this many of its SE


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


def arm_knobs(record: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """{"grpo" | "sft": the knobs that gate arm trained with}, from the record's budget."""
    b = record["budget"]
    return {
        "grpo": {k: b[k] for k in ("lr", "temperature", "beta")},
        "sft": {"sft_lr": b["sft_lr"]} | sft_sigma(b),
    }


def arm_runs(record: dict[str, Any], seeds: list[int]) -> dict[str, list[str]]:
    """{"grpo" | "sft": the run names of that gate arm}: the budget's knobs on each of ``seeds``, named
    as ``gate.grpo_job`` and ``gate.sft_job`` name them."""
    return {kind: [candidate_name(kind, k, seed) for seed in seeds] for kind, k in arm_knobs(record).items()}


def pool_plan(fraction: float) -> str:
    return f"{RANDOM_PLAN}-pool{fraction:g}"


def pool_jobs(
    record: dict[str, Any], s: rp.Settings, fractions: tuple[float, ...], seed: int
) -> list[rp.Job]:
    """The gate's SFT run of ``seed`` on each fraction of the pool (``pool_plan``): its knobs, its
    seed, another manifest, a name of its own."""
    job = sft_job(arm_knobs(record)["sft"], seed, s)
    return [replace(job, name=f"{job.name}-pool{f:g}", plan=pool_plan(f)) for f in fractions]


def pool_curve(points: list[dict[str, Any]]) -> dict[str, Any]:
    """Least squares of val gain on log2(pool size) over ``points`` (``n_train``, ``val_gain``): the
    gain per doubling of the pool and the pool size where the line reaches ``MIN_GAIN`` (None where
    the gain does not grow with the pool), and whether that size lies beyond the largest pool."""
    x = np.log2([p["n_train"] for p in points])
    y = np.array([p["val_gain"] for p in points])
    slope, intercept = np.polyfit(x, y, 1)
    need = float(2 ** ((MIN_GAIN - intercept) / slope)) if slope > 0 else None
    return {
        "gain_per_doubling": float(slope),
        "intercept": float(intercept),
        "pool_for_min_gain": need,
        "extrapolated": need is not None and need > max(p["n_train"] for p in points),
    }


def larger_pool(work: Path, s: rp.Settings, multiple: float) -> Workspace:
    """``<work>/pool-x<multiple>/ws``: the driving train splits of a benchmark like the gate's (its
    seed, noise and sizes) with ``multiple`` times its driving train images (rounded), written into
    ``<work>/pool-x<multiple>/data``; a ``BenchmarkError`` where any other sample differs from the
    gate's benchmark's (its val samples are the ones the run is evaluated on)."""
    root = work / f"pool-x{multiple:g}"
    sizes = repro_data.with_train_multiple(s.sizes, multiple)
    entries = repro_data.write_benchmark(root / "data", s.bench_seed, noise=s.noise, sizes=sizes)
    same_held_out(work / "data" / "latent.parquet", root / "data" / "latent.parquet")
    ws = Workspace(root / "ws")
    rp._convert(ws, {f"{d}-train": entries[f"{d}-train"] for d in rp.DRIVING})
    return ws


def same_held_out(gate_latent: Path, larger_latent: Path) -> None:
    """Refuse (``BenchmarkError``, one line) a larger benchmark whose samples outside the driving
    train splits are not the gate's benchmark's, row for row."""

    def rest(path: Path) -> pl.DataFrame:
        train = pl.col("dataset").is_in(list(rp.DRIVING)) & (pl.col("split") == "train")
        return pl.read_parquet(path).filter(~train)

    if not rest(gate_latent).equals(rest(larger_latent)):
        raise repro_data.BenchmarkError(
            f"{larger_latent}: its samples outside the driving train splits are not those of "
            f"{gate_latent}: its val gains would not be comparable"
        )


def beyond(curve: dict[str, Any], point: dict[str, Any], z_line: float = Z_LINE) -> dict[str, Any]:
    """A larger pool's ``point`` (``n_train``, ``val_gain``, ``se``) against ``curve``'s prediction
    (``pool_curve`` of the shares up to 1): on, below or above the line, and the gate's bar."""
    predicted = curve["intercept"] + curve["gain_per_doubling"] * math.log2(point["n_train"])
    off = point["val_gain"] - predicted
    side = "on" if abs(off) <= z_line * point["se"] else ("below" if off < 0 else "above")
    return {
        "predicted": float(predicted),
        "off_line": float(off),
        "line": side,
        "reaches_bar": bool(point["val_gain"] >= MIN_GAIN and point["val_gain"] > Z * point["se"]),
    }


def pool_gains(
    work: Path,
    s: rp.Settings,
    record: dict[str, Any],
    fractions: tuple[float, ...],
    seed: int,
    n_jobs: int,
    console: Console,
    store: Path | None,
) -> dict[str, Any] | None:
    """The SFT arm's val gain by pool size (module docstring), or None where a run failed (said on
    ``console``) or the full pool's run of ``seed`` has no val evaluation in ``work``."""
    full = candidate_name("sft", arm_knobs(record)["sft"], seed)
    if not (work / "evals" / f"{full}-val.json").is_file():
        console.print(f"[red]{work}: no val evaluation of {full} (is seed {seed} one of the gate's?)")
        return None
    for f in fractions:
        if f < 1:
            note = f"none: random mixing over {f:g} of every dataset's driving train samples"
            rp.untiered_manifest(work, pool_plan(f), rp.DRIVING, "coda", s.steps, note, fraction=f)
        else:
            note = f"none: random mixing over a benchmark with {f:g} x the gate's driving train images"
            ws = larger_pool(work, s, f)
            rp.untiered_manifest(work, pool_plan(f), rp.DRIVING, "coda", s.steps, note, ws=ws)
    jobs = pool_jobs(record, s, fractions, seed)
    res = rp.train_all(work, s, jobs, n_jobs, console, f"SFT on part of the pool (seed {seed}, val)", store)
    failed = sorted(k for k, v in res.items() if "error" in v)
    if failed:
        console.print(f"[red]{len(failed)} pool run(s) failed: {', '.join(failed)}")
        return None
    start = driving_iou(work / "evals" / "start-val.json")
    runs = [(f, j.name, res[j.name]["evals"]["val"], j.plan) for f, j in zip(fractions, jobs, strict=True)]
    points = []
    for f, name, path, plan in [*runs, (1.0, full, str(work / "evals" / f"{full}-val.json"), RANDOM_PLAN)]:
        gain, se = paired_gain(start["iou"].to_numpy(), _stack(start, [path]))
        n = pl.scan_parquet(work / "manifests" / plan / "*.parquet").select(pl.len()).collect().item()
        points.append({"fraction": f, "n_train": n, "val_gain": gain, "se": se, "run": name})
    points.sort(key=lambda p: p["n_train"])
    out = {"seed": seed, "points": points} | pool_curve([p for p in points if p["fraction"] <= 1])
    larger = [p for p in points if p["fraction"] > 1]
    for p in larger:  # judged against the line of the pool's own points
        p |= beyond(out, p)
    if larger:
        out["all_points"] = pool_curve(points)
    return out


def train_eval(work: Path, s: rp.Settings, name: str, model: Path) -> str:
    """``model``'s greedy evaluation on the driving train samples, cached in
    ``evals/<name>-train.json``."""
    path = work / "evals" / f"{name}-train.json"
    if not path.exists():
        backend = load_backend(str(model), batch_size=s.eval_batch)
        rp._evaluate(backend, Workspace(work / "ws"), s, "train", path)
    return str(path)


def gate_settings(work: Path) -> rp.Settings:
    """The Settings the gate trained in ``work`` with (its ``gate-settings.json``)."""
    return rp.settings_from_record(json.loads((work / "gate-settings.json").read_text())["settings"])


def fit(work: Path, s: rp.Settings, gate_record: Path, record: dict[str, Any]) -> dict[str, Any] | None:
    """The fit record of the gate at ``gate_record`` (``record``, its contents) trained in ``work``
    with ``s`` (module docstring), or None where no arm has its models there."""
    runs = work / "ws" / "runs"
    arms = arm_runs(record, list(s.seeds))
    missing = {k: [n for n in names if not (runs / n / "model").is_dir()] for k, names in arms.items()}
    if all(missing.values()):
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
            lost = f"{len(missing[kind])} of its {len(names)} runs"
            out["arms"][kind] = {"skipped": f"no model in {runs} for {lost} (restored from a store?)"}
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
    lines = [f"Fit of `{r['gate']}` (model {r['model'][:12]})", ""]
    if "arms" in r:
        lines += fit_table(r)
    if "pools" in r:
        lines += ["", *pool_table(r["pools"])] if "arms" in r else pool_table(r["pools"])
    return "\n".join(lines) + "\n"


def fit_table(r: dict[str, Any]) -> list[str]:
    lines = [
        f"Each arm's gain on the driving train samples it trained on ({r['n_train_driving']}) beside its "
        f"gain on driving val ({r['n_val_driving']}), greedy, points; it learns its prompts beyond the "
        f"task when the gap is > {r['rule']['z']:g} SE",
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
    return lines


def pool_table(p: dict[str, Any]) -> list[str]:
    need = p["pool_for_min_gain"]
    said = (
        "the gain does not grow with the pool"
        if need is None
        else f"the line reaches {100 * MIN_GAIN:.0f} points at a pool of {need:,.0f} samples"
        + (" (an extrapolation beyond the pool)" if p["extrapolated"] else "")
    )
    lines = [
        f"SFT's val gain by the size of its train pool (seed {p['seed']}, the same budget; points, SE over "
        f"the val samples): {_pts(p['gain_per_doubling'])} per doubling; {said}",
        "",
        "| share of the pool | samples | val gain | SE |",
        "| ---: | ---: | ---: | ---: |",
    ]
    for q in p["points"]:
        if q["fraction"] <= 1:
            lines.append(
                f"| {q['fraction']:g} | {q['n_train']:,} | {_pts(q['val_gain'])} | {100 * q['se']:.1f} |"
            )
    larger = [q for q in p["points"] if q["fraction"] > 1]
    if larger:
        every = p["all_points"]
        lines += [
            "",
            f"Larger pools (a benchmark with that many times the gate's driving train images, the same "
            f"val samples), against the line of the pool's own points: on it within {Z_LINE:g} SE; the "
            f"gate's bar for one seed: >= {100 * MIN_GAIN:.0f} points and > {Z:g} SE. The line through "
            f"every point: {_pts(every['gain_per_doubling'])} per doubling",
            "",
            "| times the pool | samples | val gain | SE | the line's prediction | off the line | on the line | the gate's bar |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |",
        ]
        for q in larger:
            lines.append(
                f"| {q['fraction']:g} | {q['n_train']:,} | {_pts(q['val_gain'])} | {100 * q['se']:.1f} | "
                f"{_pts(q['predicted'])} | {_pts(q['off_line'])} | {q['line']} | "
                f"{'reached' if q['reaches_bar'] else 'not reached'} |"
            )
    return lines


def plot(r: dict[str, Any], path: Path) -> Path:
    """``fit.png``: each evaluated arm's train and val gain, with ±1 SE; and SFT's val gain by pool
    size with its fitted line, where the record has them."""
    arms = {k: a for k, a in (r.get("arms") or {}).items() if "skipped" not in a}
    panels = [n for n, there in (("fit", arms), ("pools", "pools" in r)) if there]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.5), squeeze=False)
    ax = dict(zip(panels, axes[0], strict=True))
    if arms:
        x = np.arange(len(arms))
        for i, (side, colour) in enumerate((("train", "tab:blue"), ("val", "tab:orange"))):
            ys = [100 * a[f"{side}_gain"] for a in arms.values()]
            es = [100 * a[f"{side}_se"] for a in arms.values()]
            ax["fit"].bar(
                x + (i - 0.5) * 0.38, ys, 0.38, yerr=es, capsize=3, color=colour, label=f"{side} (driving)"
            )
        ax["fit"].set_xticks(x, [k.upper() for k in arms])
        ax["fit"].axhline(0, color="k", lw=0.8)
        ax["fit"].set_ylabel("gain over the start, mIoU points")
        ax["fit"].set_title("Gain on the samples trained on, and on new ones", fontsize=9)
        ax["fit"].legend(fontsize=8)
    if "pools" in r:
        p, a = r["pools"], ax["pools"]
        n = np.array([q["n_train"] for q in p["points"]], dtype=float)
        for larger, style, label in ((False, "o", "shares of the pool"), (True, "s", "larger pools")):
            qs = [q for q in p["points"] if (q["fraction"] > 1) == larger]
            if qs:
                a.errorbar(
                    [q["n_train"] for q in qs],
                    [100 * q["val_gain"] for q in qs],
                    [100 * q["se"] for q in qs],
                    fmt=style,
                    label=label,
                )
        grid = np.geomspace(n.min(), max(n.max(), p["pool_for_min_gain"] or 0.0), 50)
        a.plot(
            grid,
            100 * (p["intercept"] + p["gain_per_doubling"] * np.log2(grid)),
            lw=1,
            label="least squares (shares of the pool)",
        )
        a.axhline(100 * MIN_GAIN, color="k", lw=0.8, ls=":", label="the gate's bar")
        a.set_xscale("log", base=2)
        a.set_xlabel("driving train samples in the pool")
        a.set_ylabel("SFT's val gain, mIoU points")
        a.set_title(f"SFT's gain by pool size (seed {p['seed']})", fontsize=9)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fraction_list(text: str | None) -> tuple[float, ...]:
    """``--pools`` as positive shares other than 1 (below 1: fractions of the pool; above: larger
    pools), ascending (() where not given); a typer.BadParameter where one is not."""
    if text is None:
        return ()
    try:
        fractions = tuple(sorted({float(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise typer.BadParameter(f"{text!r}: a comma list of fractions", param_hint="--pools") from None
    if not fractions or not all(f > 0 and f != 1 for f in fractions):
        raise typer.BadParameter(
            f"{text!r}: positive shares other than 1 (the whole pool is the gate's)", param_hint="--pools"
        )
    return fractions


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    gate: Annotated[Path, typer.Option(help="the gate record (gate.json) whose arms to judge")],
    work: Annotated[
        Path | None,
        typer.Option(help="the gate's work folder (default workspace/<the record's folder name>)"),
    ] = None,
    pools: Annotated[
        str | None,
        typer.Option(
            help="SFT trained again on these shares of the pool, a comma list (e.g. 0.25,0.5; above 1: larger pools)"
        ),
    ] = None,
    pool_seed: Annotated[
        int | None, typer.Option(help="the seed of those runs (default the gate's first)")
    ] = None,
    jobs: Annotated[int, typer.Option(help="runs at a time")] = 2,
    store: rp.StoreOption = None,
) -> int:
    console = Console(stderr=True)
    fractions = fraction_list(pools)
    work = work or Path("workspace") / gate.parent.name
    for p, what in ((gate, "gate record"), (work / "gate-settings.json", "gate work folder")):
        if not p.is_file():
            console.print(f"[red]{p}: not found (the {what})", highlight=False)
            return 2
    record, s = json.loads(gate.read_text()), gate_settings(work)
    r = fit(work, s, gate, record)
    if r is None and not fractions:
        console.print(
            f"[red]{work}: no gate arm has its models here (restored from a store?)", highlight=False
        )
        return 1
    r = r or {"gate": str(gate), "model": record["model"]}
    if fractions:
        seed = s.seeds[0] if pool_seed is None else pool_seed
        try:
            pooled = pool_gains(work, s, record, fractions, seed, jobs, console, store)
        except repro_data.BenchmarkError as e:
            console.print(f"[red]{e}", highlight=False)
            return 1
        if pooled is None:
            return 1
        r["pools"] = pooled
    rp._write_json(gate.parent / "fit.json", r)
    write_file_atomic(gate.parent / "fit.md", markdown(r))
    plot(r, gate.parent / "fit.png")
    console.print(markdown(r), highlight=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
