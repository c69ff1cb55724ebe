"""`make gate`: does training teach? The gate of the reproduction, fixed before any schedule is compared.

    python -m pipelines.reproduce.gate [--work workspace/gate] [--out pipelines/results/gate] [--jobs N]
                             [--quick] [--select-only]
    python -m pipelines.reproduce.gate --budget-from RECORD --steps N --seeds 4,5,6   # a confirmation
                             [--sft-coord-sigma 15]   # its SFT arm on soft coordinate targets
                             [--sft-lrs 5e-5,2.5e-5,1e-4]   # SFT's lr chosen again, on seed 7

From the grounding-stage checkpoint of the RefCOCO-pretrained ``base-refer`` (the paper's order:
grounding stage on the RefCOCO family, then the driving data), GRPO with random mixing and SFT on
the same driving train prompts must each lift driving **val** mIoU (CODA + BDD100K val) by at
least ``MIN_GAIN`` over that checkpoint, by more than ``Z`` standard errors. The rule
(``verdict``) and its thresholds are written here and tested before the run they judge.

Order of work (every step resumable, as ``pipelines.reproduce``, whose phases it reuses):

1. data        the benchmark (seed 1), converted;
2. grounding   GRPO from ``base-refer`` on the RefCOCO-family train splits: the start;
3. start       greedy evaluation of the start on the val splits;
4. selection   one seed (0) per candidate budget (``CANDIDATES``: lr, temperature, KL beta, and the
               SFT lr), on val only; the best GRPO and the best SFT candidate by driving val mIoU;
5. gate        the chosen budgets on fresh seeds (``GATE_SEEDS``: 1, 2, 3; never the selection's
               seed 0), each evaluated on val; ``gate.json`` and ``gate.md``;
6. curves      every finished GRPO run's kept checkpoints before its last step evaluated on val too,
               and its rollout IoU per 100 steps: ``gate.json``'s ``curves``, ``gate-curve.png``
               (where a gate that is not met says which lever failed).

Random mixing here is every driving train sample in one pool, drawn uniformly (no scoring, no
tiers: the gate asks whether the trainer teaches, not whether the curriculum helps).

Over 500 lines because the rule, the selection, the confirmation and the curves that explain a
verdict are one pre-registered procedure: split, a reader would check the rule across files.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
import typer
from rich.console import Console

from core.cli_options import job_main
from core.models.backend import load_backend
from core.workspace import Workspace
from pipelines.reproduce import carry
from pipelines.reproduce import data as repro_data
from pipelines.reproduce import run as rp
from pipelines.reproduce.metrics import held_out_gains, method_of, per_sample
from pipelines.reproduce.report import moving_average, plt
from pipelines.reproduce.verdicts import bootstrap_diff
from train.checkpoint import checkpoints
from train.sft import snapshots

MIN_GAIN = 0.05  # driving val mIoU, a fraction: 5 points
Z = 3.0  # standard errors the gain must exceed
N_BOOT = 2000
GATE_SEEDS = (1, 2, 3)
SELECTION_SEED = 0
# a confirmation's own SFT lr selection (--sft-lrs): a seed no gate, selection or confirmation used
SFT_RESELECTION_SEED = 7
RANDOM_PLAN = "random-mixing"
# the GRPO candidates, one knob at a time from the first (the reproduction's default budget was
# 120 steps x 4 prompts at lr 2e-4: issue 27 found its step too large and its budget too small)
GRPO_DEFAULT = {"lr": 5e-5, "temperature": 1.0, "beta": 0.04}
CANDIDATES: tuple[dict[str, Any], ...] = (
    GRPO_DEFAULT,
    {**GRPO_DEFAULT, "lr": 2e-5},
    {**GRPO_DEFAULT, "lr": 1.5e-4},
    {**GRPO_DEFAULT, "temperature": 0.7},
    {**GRPO_DEFAULT, "beta": 0.0},
)
SFT_CANDIDATES: tuple[float, ...] = (5e-5, 2e-4)

# the reproduction's full step shape (rp.FULL): from base-refer, 600 steps of 8 prompts x G = 8
# (4,800 prompt visits a run), micro-batches of 32, one generation call and one reference pass a
# step (rollout_batch_size 64, bench_grpo_step)
GATE = replace(rp.FULL, seeds=GATE_SEEDS, grad_var_every=0)
QUICK = replace(
    rp.QUICK, base_model="tiny", seeds=(1,), steps=4, batch_size=16, micro_batch_size=16, grad_var_every=0
)


# ----------------------------------------------------------------------------------------------
# the rule


def paired_gain(
    start: np.ndarray, runs: np.ndarray, n_boot: int = N_BOOT, seed: int = 0
) -> tuple[float, float]:
    """(gain, its standard error) of ``runs`` [S, n] (per-sample IoU of S seeds) over ``start`` [n]
    (the same n samples): gain = mean over seeds and samples of (run - start). The standard error
    is the spread of that mean under the reproduction's paired bootstrap
    (``verdicts.bootstrap_diff``: the samples resampled once for the runs and the start, the
    seeds on their own), so it counts both the val set's noise and the seeds'."""
    start, runs = np.asarray(start, dtype=float), np.asarray(runs, dtype=float)
    if runs.ndim != 2 or runs.shape[1] != start.shape[0] or start.shape[0] == 0:
        raise ValueError(f"runs must be [seeds, {start.shape[0]}] over the start's samples, got {runs.shape}")
    draws = bootstrap_diff(runs, start, n_boot, seed)
    return float((runs - start[None, :]).mean()), float(draws.std(ddof=1))


def verdict(start: np.ndarray, runs: np.ndarray, min_gain: float = MIN_GAIN, z: float = Z) -> dict[str, Any]:
    """One arm's gate: passes when its gain is at least ``min_gain`` and more than ``z`` standard
    errors (``paired_gain``)."""
    gain, se = paired_gain(start, runs)
    return {
        "gain": gain,
        "se": se,
        "seeds": int(np.asarray(runs).shape[0]),
        "passed": bool(gain >= min_gain and gain > z * se),
    }


# ----------------------------------------------------------------------------------------------
# the runs


def random_manifest(work: Path, s: rp.Settings) -> dict[str, Any]:
    """Every driving train sample in one pool per dataset, one stage: random mixing without tiers."""
    note = "none: random mixing over every driving train sample"
    return rp.untiered_manifest(work, RANDOM_PLAN, rp.DRIVING, "coda", s.steps, note)


def driving_iou(path: str | Path) -> pl.DataFrame:
    """sample_id, iou of the driving (CODA + BDD100K) samples of an evaluation file."""
    return per_sample(path).filter(pl.col("dataset").is_in(list(rp.DRIVING))).select("sample_id", "iou")


def _stack(start: pl.DataFrame, paths: list[str]) -> np.ndarray:
    """[S, n] IoU of each evaluation, in the start's sample order."""
    rows = []
    for p in paths:
        df = start.select("sample_id").join(driving_iou(p), on="sample_id", how="left")
        if df["iou"].null_count():
            raise ValueError(f"{p}: misses driving val samples the start was evaluated on")
        rows.append(df["iou"].to_numpy())
    return np.stack(rows)


def candidate_name(kind: str, knobs: dict[str, Any], seed: int) -> str:
    return f"gate-{kind}-" + "-".join(f"{k}{v:g}" for k, v in sorted(knobs.items())) + f"-s{seed}"


def _differ(s: rp.Settings, knobs: dict[str, Any], names: tuple[str, ...]) -> dict[str, Any]:
    """The knobs among ``names`` whose value is not ``s``'s: a run's overrides (``rp.run_job`` reads
    temperature and sft_lr there too), so that every candidate runs under the one Settings."""
    return {k: v for k, v in knobs.items() if k in names and getattr(s, k) != v}


def grpo_job(knobs: dict[str, Any], seed: int, s: rp.Settings = GATE) -> rp.Job:
    over = {k: v for k, v in knobs.items() if k in ("lr", "beta", "iou_weight")}
    over |= _differ(s, knobs, ("temperature",))
    return rp.Job(candidate_name("grpo", knobs, seed), "grpo", RANDOM_PLAN, seed, over, evals=("val",))


def start_eval(work: Path, s: rp.Settings) -> str:
    """The grounding checkpoint's greedy evaluation on the val splits (the gate's start row)."""
    path = work / "evals" / "start-val.json"
    if not path.exists():
        backend = load_backend(str(rp.grounding_model(work)), batch_size=s.eval_batch)
        rp._evaluate(backend, Workspace(work / "ws"), s, "val", path)
    return str(path)


def sft_job(knobs: dict[str, Any], seed: int, s: rp.Settings = GATE) -> rp.Job:
    """``knobs``: sft_lr, and ``sft_coord_sigma`` only where it is not 0 (soft coordinate targets,
    a confirmation's ``--sft-coord-sigma``: plain SFT keeps its run names and keys)."""
    over = _differ(s, knobs, ("sft_lr",)) | sft_sigma(knobs)
    return rp.Job(candidate_name("sft", knobs, seed), "sft", RANDOM_PLAN, seed, over, evals=("val",))


# ----------------------------------------------------------------------------------------------
# the curves and the held-out factors: where a gate that is not met says which lever failed


def held_out(
    work: Path, truth: pl.DataFrame, start_path: str, todo: list[rp.Job], done: dict
) -> dict[str, Any]:
    """{factor: {"grpo" | "sft": {"unseen": [mean, sd, n], "seen": ...}}}: each gate arm's gain in
    driving val IoU on the samples that hold a factor ``base-refer`` never saw and on the others
    (``metrics.held_out_gains``, the reproduction's table, on val)."""
    results = {"start": {"evals": {"val": start_path}}} | {j.name: done[j.name] for j in todo}
    kinds = {method_of(j.name): j.kind for j in todo}
    held = held_out_gains(Workspace(work / "ws"), truth, results, list(kinds), "start", split="val")
    return {factor: {kinds[m]: v for m, v in by.items()} for factor, by in held.items()}


def run_rows(work: Path, name: str, result: dict[str, Any]) -> list[dict[str, Any]]:
    """A finished run's per-step metrics: its ``metrics.jsonl`` where the run trained in ``work``,
    else the copy its record holds (a run restored from the store, ``carry``, has no run folder)."""
    path = work / "ws" / "runs" / name / "metrics.jsonl"
    if path.is_file():
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return list(result.get("metrics") or [])


def metric_by_step(rows: list[dict[str, Any]], key: str) -> dict[int, float]:
    """{step: value of ``key``} from a run's per-step metrics (``run_rows``), in step order; steps
    without the key are skipped, and a step a resumed run wrote again keeps its last value."""
    by_step: dict[int, float] = {}
    for m in rows:
        if isinstance(m.get(key), int | float):
            by_step[int(m["step"])] = float(m[key])
    return dict(sorted(by_step.items()))


def train_curve(rows: list[dict[str, Any]], key: str, every: int = 100) -> list[float]:
    """The mean of ``key`` (``iou``: the rollouts' mean IoU, for GRPO; ``loss`` for SFT) over each
    ``every`` steps of a run's per-step metrics (``metric_by_step``)."""
    bins: dict[int, list[float]] = {}
    for step, v in metric_by_step(rows, key).items():
        bins.setdefault((step - 1) // every, []).append(v)
    return [float(np.mean(bins[b])) for b in sorted(bins)]


def val_curve(
    work: Path, s: rp.Settings, job: rp.Job, final_eval: str, start_miou: float
) -> list[list[float]]:
    """[[step, driving val mIoU]]: the start (step 0), each kept checkpoint (GRPO) or snapshot (SFT)
    before the last step (greedy evaluation on val, cached in ``evals/<run>-step<N>-val.json``) and
    the run's end. A run restored from the store has none left: its curve is the start and the end."""
    points = [[0, start_miou]]
    kept = snapshots if job.kind == "sft" else checkpoints
    for ckpt in kept(work / "ws" / "runs" / job.name):
        step = int(ckpt.name.split("-")[1])
        if step < s.steps:
            points.append([step, checkpoint_val(work, s, job.name, ckpt)])
    return points + [[s.steps, float(driving_iou(final_eval)["iou"].mean())]]


def checkpoint_val(work: Path, s: rp.Settings, name: str, ckpt: Path) -> float:
    """Driving val mIoU of run ``name``'s kept checkpoint or snapshot ``ckpt`` (``step-<N>``), by greedy
    evaluation on val, cached in ``evals/<name>-step<N>-val.json``."""
    path = work / "evals" / f"{name}-step{int(ckpt.name.split('-')[1])}-val.json"
    if not path.exists():
        backend = load_backend(str(ckpt / "model"), batch_size=s.eval_batch)
        rp._evaluate(backend, Workspace(work / "ws"), s, "val", path)
    return float(driving_iou(path)["iou"].mean())


def curves(work: Path, s: rp.Settings, jobs: list[rp.Job], res: dict, start_miou: float) -> dict[str, Any]:
    """Per finished run: its kind, its val curve and its training curve per 100 steps."""
    out = {}
    for job in jobs:
        r = res.get(job.name) or {}
        if "evals" not in r:
            continue
        key = "iou" if job.kind == "grpo" else "loss"
        out[job.name] = {
            "kind": job.kind,
            "val": val_curve(work, s, job, r["evals"]["val"], start_miou),
            f"{'rollout_iou' if key == 'iou' else 'loss'}_per_100": train_curve(
                run_rows(work, job.name, r), key
            ),
        }
    return out


def plot_curves(record: dict[str, Any], rows: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    """``gate-curve.png``: GRPO's rollout IoU and SFT's loss by step (moving average of each run's
    per-step ``rows``), and every run's driving val mIoU at the start, its kept checkpoints and its
    end, against the gate's bar."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    start = record["start_val_driving_miou"]
    bar = start + record["rule"]["min_gain"]
    colours = plt.cm.tab20(np.linspace(0, 1, 20))
    for i, (name, c) in enumerate(record["curves"].items()):
        label, colour = name.removeprefix("gate-"), colours[i % 20]  # one colour per run in every panel
        key, ax = ("iou", axes[0]) if c["kind"] == "grpo" else ("loss", axes[1])
        ys = metric_by_step(rows.get(name, []), key)
        ax.plot(list(ys), moving_average(np.array(list(ys.values())), 50), label=label, lw=1, color=colour)
        v = np.array(c["val"])
        ls = "-" if c["kind"] == "grpo" else "--"
        axes[2].plot(v[:, 0], 100 * v[:, 1], marker="o", ls=ls, label=label, color=colour)
    axes[2].axhline(100 * bar, color="k", lw=0.8, ls=":", label="the gate's bar (start + 5)")
    axes[2].axhline(100 * start, color="grey", lw=0.8)
    for ax, title in zip(
        axes,
        (
            "GRPO: rollout mean IoU (its own temperature; moving average of 50 steps)",
            "SFT: loss (the same)",
            "driving val mIoU (greedy; SFT dashed)",
        ),
        strict=True,
    ):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step")
        ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def select(
    work: Path,
    s: rp.Settings,
    n_jobs: int,
    console: Console,
    candidates: tuple[dict[str, Any], ...],
    sft_lrs: tuple[float, ...],
) -> tuple[dict, dict, dict, list[rp.Job], dict] | None:
    """The selection: one run (seed 0) per candidate, judged on val; (the GRPO knobs chosen, the
    SFT knobs chosen, the record's selection rows, the runs, their results), or None when a run
    failed (said on ``console``). The best on val wins; a tie goes to the earlier candidate."""
    sft_knobs = [{"sft_lr": lr} for lr in sft_lrs]
    grpo_sel = [grpo_job(k, SELECTION_SEED, s) for k in candidates]
    sft_sel = [sft_job(k, SELECTION_SEED, s) for k in sft_knobs]
    res = rp.train_all(work, s, grpo_sel + sft_sel, n_jobs, console, "selection (seed 0, val)")
    failed = sorted(k for k, v in res.items() if "error" in v)
    if failed:
        console.print(f"[red]{len(failed)} selection run(s) failed: {', '.join(failed)}")
        return None

    chosen, grpo_rows = best_on_val(res, grpo_sel, list(candidates))
    chosen_sft, sft_rows = best_on_val(res, sft_sel, sft_knobs)
    selection = {"seed": SELECTION_SEED, "grpo": grpo_rows, "sft": sft_rows}
    return chosen, chosen_sft, selection, grpo_sel + sft_sel, dict(res)


def best_on_val(
    res: dict, jobs: list[rp.Job], knobs: list[dict[str, Any]]
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the knobs whose run has the highest driving val mIoU, a tie going to the earlier one; one
    row per candidate: its knobs and ``val_driving_miou``)."""
    rows = [
        {**k, "val_driving_miou": float(driving_iou(res[j.name]["evals"]["val"])["iou"].mean())}
        for j, k in zip(jobs, knobs, strict=True)
    ]
    return knobs[max(range(len(rows)), key=lambda i: (rows[i]["val_driving_miou"], -i))], rows


def reselect_sft(
    work: Path, s: rp.Settings, n_jobs: int, console: Console, fixed: dict[str, Any], store: Path | None
) -> tuple[dict, list[dict], list[rp.Job], dict] | None:
    """A confirmation's SFT lr chosen again at its own budget (``--sft-lrs``): one run per lr on
    ``SFT_RESELECTION_SEED``, judged on val as the selection is (``best_on_val``); (the SFT knobs
    chosen, the selection rows, the runs, their results), or None when a run failed."""
    knobs = [{"sft_lr": lr} | sft_sigma(fixed) for lr in fixed["sft_lrs"]]
    jobs = [sft_job(k, SFT_RESELECTION_SEED, s) for k in knobs]
    title = f"SFT lr selection (seed {SFT_RESELECTION_SEED}, val)"
    res = rp.train_all(work, s, jobs, n_jobs, console, title, store)
    failed = sorted(k for k, v in res.items() if "error" in v)
    if failed:
        console.print(f"[red]{len(failed)} SFT selection run(s) failed: {', '.join(failed)}")
        return None
    chosen, rows = best_on_val(res, jobs, knobs)
    return chosen, rows, jobs, dict(res)


def fixed_budget(path: Path, s: rp.Settings) -> dict[str, Any]:
    """The knobs an earlier gate record chose (lr, temperature, beta, sft_lr) and where they came
    from: what a confirmation gate (``--budget-from``) trains with instead of selecting. A
    ValueError as ``rp.read_gate_record``'s: the record missing, not a gate record, or made on
    another starting model than ``s``'s (its knobs were chosen for that one)."""
    budget = rp.read_gate_record(Path(path), s)[1]
    return {k: budget[k] for k in rp.BUDGET_KNOBS} | sft_sigma(budget) | {"from": str(path)}


def sft_sigma(knobs: dict[str, Any]) -> dict[str, float]:
    """{"sft_coord_sigma": sigma} where ``knobs`` set a non-zero one, else {}: plain SFT's knobs,
    names and job keys stay those of every gate before the knob existed."""
    sigma = float(knobs.get("sft_coord_sigma") or 0.0)
    return {"sft_coord_sigma": sigma} if sigma else {}


def gate(
    s: rp.Settings,
    work: Path,
    out: Path,
    n_jobs: int,
    console: Console,
    select_only: bool = False,
    candidates: tuple[dict[str, Any], ...] = CANDIDATES,
    sft_lrs: tuple[float, ...] = SFT_CANDIDATES,
    fixed: dict[str, Any] | None = None,
    store: Path | None = None,
) -> int:
    """The gate's phases (module docstring); ``fixed`` (``fixed_budget``): skip the selection and
    train the gate runs at those knobs, a confirmation of an earlier gate's choice at another
    budget or on other seeds. With ``store`` (``carry``, as the reproduction's), the grounding stage
    and every finished gate run are kept there and restored where their key is unchanged: what lets
    a gate longer than a session span sessions."""
    t0 = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    mine = {"settings": rp.settings_record(s), "candidates": candidates, "sft_lrs": sft_lrs}
    mine = json.loads(json.dumps(mine if fixed is None else mine | {"fixed": fixed}))
    settings_file = work / "gate-settings.json"
    if settings_file.exists() and json.loads(settings_file.read_text()) != mine:
        console.print(f"[red]{work}: made with other settings; remove it or pass another --work")
        return 2
    rp._write_json(settings_file, mine)
    truth = rp.prepare(work, s, console)[1]
    rp.grounding_manifest(work, s)
    ground = rp.train_all(work, s, rp.grounding_jobs(s)[:1], n_jobs, console, "grounding stage", store)
    if "error" in ground[rp.GROUNDING_RUN]:
        console.print(f"[red]the grounding stage failed: {ground[rp.GROUNDING_RUN]['error']}")
        return 1
    random_manifest(work, s)
    start_path = start_eval(work, s)
    start = driving_iou(start_path)
    start_miou = float(start["iou"].mean())

    if fixed is None:  # selection: seed 0 only, val only
        picked = select(work, s, n_jobs, console, candidates, sft_lrs)
        if picked is None:
            return 1
        chosen, chosen_sft, selection, finished, done = picked
    else:  # a confirmation gate: the knobs an earlier gate chose, no selection of its own
        chosen = {k: fixed[k] for k in ("lr", "temperature", "beta")}
        chosen_sft = {"sft_lr": fixed["sft_lr"]} | sft_sigma(fixed)
        selection, finished, done = {"from": fixed["from"], "grpo": [], "sft": []}, [], {}
        if fixed.get("sft_lrs"):  # but SFT's lr chosen again at this budget, on a seed of its own
            picked = reselect_sft(work, s, n_jobs, console, fixed, store)
            if picked is None:
                return 1
            chosen_sft, rows, finished, done = picked
            selection |= {"sft": rows, "sft_seed": SFT_RESELECTION_SEED}
    record: dict[str, Any] = {
        "model": load_backend(s.base_model).fingerprint,
        "start_val_driving_miou": start_miou,
        "n_val_driving": start.height,
        "sizes": s.sizes,
        "train_multiple": (fixed or {}).get("train_multiple", 1.0),
        "rule": {"min_gain": MIN_GAIN, "z": Z, "se": "paired bootstrap over val samples and seeds"},
        "selection": selection,
        "budget": {
            "steps": s.steps,
            "prompts_per_step": s.prompts_per_step,
            "group_size": s.group_size,
            **{k: chosen[k] for k in ("lr", "temperature", "beta")},
            "sft_lr": chosen_sft["sft_lr"],
            "sft_coord_sigma": chosen_sft.get("sft_coord_sigma", 0.0),
        },
    }
    if not select_only:
        # the shorter SFT runs first: a session that ends mid-gate has kept the most finished runs
        todo = [sft_job(chosen_sft, seed, s) for seed in s.seeds] + [
            grpo_job(chosen, seed, s) for seed in s.seeds
        ]
        res = rp.train_all(work, s, todo, n_jobs, console, "gate (fresh seeds, val)", store)
        finished, done = finished + todo, done | res
        failed = sorted(k for k, v in res.items() if "error" in v)
        if failed:
            console.print(f"[red]{len(failed)} gate run(s) failed: {', '.join(failed)}")
            return 1
        arms = {}
        for kind in ("grpo", "sft"):
            paths = [res[j.name]["evals"]["val"] for j in todo if j.kind == kind]
            runs = _stack(start, paths)
            arms[kind] = verdict(start["iou"].to_numpy(), runs) | {"miou": float(runs.mean())}
        record["held_out"] = held_out(work, truth, start_path, todo, done)
        record |= {
            "grpo_val_driving_miou": arms["grpo"]["miou"],
            "sft_val_driving_miou": arms["sft"]["miou"],
            "grpo_se": arms["grpo"]["se"],
            "sft_se": arms["sft"]["se"],
            "arms": arms,
            "passed": all(a["passed"] for a in arms.values()),
        }
    record["curves"] = curves(work, s, finished, done, start_miou)
    record["seconds"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    rp._write_json(out / "gate.json", record)
    (out / "gate.md").write_text(markdown(record))
    plot_curves(
        record, {n: run_rows(work, n, done.get(n) or {}) for n in record["curves"]}, out / "gate-curve.png"
    )
    console.print(markdown(record), highlight=False)
    return 0


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def markdown(r: dict[str, Any]) -> str:
    b = r["budget"]
    lines = [
        f"Gate on `base-refer` ({r['model'][:12]}): driving val mIoU ({r['n_val_driving']} samples), "
        f"{b['steps']} steps x {b['prompts_per_step']} prompts (G = {b['group_size']}); passes at a gain of "
        f">= {_pct(r['rule']['min_gain'])} points and > {r['rule']['z']:g} SE",
        "",
    ]
    if r["selection"].get("from"):
        lines += [
            f"A confirmation gate: the knobs of `{r['selection']['from']}`"
            + (
                ", SFT's lr selected again at this budget."
                if r["selection"]["sft"]
                else ", no selection of its own."
            ),
            "",
        ]
    if r.get("train_multiple", 1.0) != 1.0:
        lines += [
            f"On a benchmark with {r['train_multiple']:g} x the driving train images (CODA "
            f"{r['sizes']['coda_train']}, BDD100K {r['sizes']['bdd_train']}); the same val samples.",
            "",
        ]
    lines += [
        "| run | lr | temperature | beta | driving val mIoU | gain | SE | passed |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
        f"| grounding checkpoint (start) | | | | {_pct(r['start_val_driving_miou'])} | | | |",
    ]
    for row in r["selection"]["grpo"]:
        lines.append(
            f"| selection: GRPO random, seed 0 | {row['lr']:g} | {row['temperature']:g} | {row['beta']:g} | "
            f"{_pct(row['val_driving_miou'])} | {_pct(row['val_driving_miou'] - r['start_val_driving_miou'])} | | |"
        )
    for row in r["selection"]["sft"]:
        lines.append(
            f"| selection: SFT, seed {r['selection'].get('sft_seed', SELECTION_SEED)} | {row['sft_lr']:g} | | | "
            f"{_pct(row['val_driving_miou'])} | "
            f"{_pct(row['val_driving_miou'] - r['start_val_driving_miou'])} | | |"
        )
    sigma = b.get("sft_coord_sigma") or 0.0
    sft_label = f"SFT, soft coordinates (sigma {sigma:g})" if sigma else "SFT"
    for kind, label in (("grpo", "GRPO random"), ("sft", sft_label)):
        a = (r.get("arms") or {}).get(kind)
        if a:
            lr = b["lr"] if kind == "grpo" else b["sft_lr"]
            lines.append(
                f"| gate: {label}, {a['seeds']} fresh seeds | {lr:g} | | | {_pct(a['miou'])} | "
                f"{_pct(a['gain'])} | {_pct(a['se'])} | {'yes' if a['passed'] else 'no'} |"
            )
    if "passed" in r:
        lines += ["", f"Gate {'met' if r['passed'] else 'not met'}."]
    if r.get("held_out"):
        lines += ["", *held_out_table(r["held_out"])]
    if r.get("curves"):
        lines += ["", *curve_table(r["curves"])]
    return "\n".join(lines) + "\n"


def held_out_table(held: dict[str, Any]) -> list[str]:
    """The gate arms' gains on what ``base-refer`` never saw and on the rest (driving val, points)."""

    def cell(side) -> str:
        mean, sd, n = side
        return "-" if mean is None else f"{100 * mean:+.1f} ± {100 * sd:.1f} ({n})"

    lines = [
        "Gain by held-out factor (driving val, points, mean ± SD over the gate seeds, samples in brackets)",
        "",
        "| factor | arm | never seen | seen |",
        "| --- | --- | ---: | ---: |",
    ]
    for factor, arms in held.items():
        for kind, v in arms.items():
            lines.append(f"| {factor} | {kind.upper()} | {cell(v['unseen'])} | {cell(v['seen'])} |")
    return lines


def curve_table(curves: dict[str, Any]) -> list[str]:
    """The curves in ``gate.md``: each run's driving val mIoU by step and its training curve per
    100 steps (GRPO: the rollouts' mean IoU at its own temperature; SFT: the loss)."""
    steps = sorted({int(p[0]) for c in curves.values() for p in c["val"]})
    n = max(len(c.get("rollout_iou_per_100") or c.get("loss_per_100") or []) for c in curves.values())
    lines = [
        "Curves (`gate-curve.png`): driving val mIoU at each kept checkpoint, and the training curve's "
        "mean per 100 steps (GRPO: rollout IoU x 100; SFT: loss)",
        "",
        "| run | "
        + " | ".join(f"val @{t}" for t in steps)
        + " | "
        + " | ".join(f"train {100 * i + 1}-{100 * (i + 1)}" for i in range(n))
        + " |",
        "| --- |" + " ---: |" * (len(steps) + n),
    ]
    for name, c in curves.items():
        val = {int(p[0]): p[1] for p in c["val"]}
        train = c.get("rollout_iou_per_100") or c.get("loss_per_100") or []
        scale = 100 if c["kind"] == "grpo" else 1
        lines.append(
            f"| {name.removeprefix('gate-')} | "
            + " | ".join(_pct(val.get(t)) for t in steps)
            + " | "
            + " | ".join(f"{scale * x:.{1 if scale == 100 else 3}f}" for x in train)
            + " |" * (n - len(train) + 1)
        )
    return lines


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    quick: Annotated[bool, typer.Option(help="tiny benchmark and model, a few steps (tests)")] = False,
    work: Annotated[Path | None, typer.Option(help="default workspace/gate[-quick]")] = None,
    out: Annotated[
        Path | None, typer.Option(help="default pipelines/results/gate, or <work>/results")
    ] = None,
    jobs: Annotated[int, typer.Option(help="runs at a time")] = 2,
    select_only: Annotated[bool, typer.Option(help="stop after the selection runs")] = False,
    budget_from: Annotated[
        Path | None,
        typer.Option(
            help="a confirmation gate: train at the knobs this gate record chose, no selection "
            "(with --steps and --seeds)"
        ),
    ] = None,
    steps: Annotated[int | None, typer.Option(help="the confirmation gate's steps")] = None,
    seeds: Annotated[
        str | None, typer.Option(help="the confirmation gate's seeds, a comma list, none of 0-3")
    ] = None,
    sft_coord_sigma: Annotated[
        float,
        typer.Option(
            help="a confirmation gate's SFT arm with soft coordinate targets this wide (train sft "
            "--coord-sigma; 0: the record's plain SFT)"
        ),
    ] = 0.0,
    sft_lrs: Annotated[
        str | None,
        typer.Option(
            help=f"a confirmation gate's SFT lr chosen again at its budget: a comma list, one run each on "
            f"seed {SFT_RESELECTION_SEED}, the best on val trains the gate's SFT arm"
        ),
    ] = None,
    train_multiple: Annotated[
        float,
        typer.Option(
            help="a confirmation gate on a benchmark with this many times the driving train images, "
            "its other splits the same (fit --pools above 1)"
        ),
    ] = 1.0,
    store: rp.StoreOption = None,
    keep: rp.KeepOption = True,
) -> int:
    s = QUICK if quick else GATE
    cands = (CANDIDATES[:2], SFT_CANDIDATES[:1]) if quick else (CANDIDATES, SFT_CANDIDATES)
    if budget_from is None:
        confirming = (steps, seeds, sft_lrs) != (None, None, None) or sft_coord_sigma or train_multiple != 1
        if confirming:
            raise typer.BadParameter(
                "--steps, --seeds, --sft-coord-sigma, --sft-lrs and --train-multiple belong to a "
                "confirmation gate",
                param_hint="--budget-from",
            )
        work = work or Path("workspace") / ("gate-quick" if quick else "gate")
        out = out or (work / "results" if quick else Path("pipelines") / "results" / "gate")
        kept = carry.store_folder(store, keep, quick, out)
        return gate(s, work, out, jobs, Console(stderr=True), select_only, *cands, store=kept)
    if select_only:
        raise typer.BadParameter(
            "a confirmation gate has no selection to stop after", param_hint="--select-only"
        )
    if sft_coord_sigma < 0:
        raise typer.BadParameter(
            f"{sft_coord_sigma:g}: 0 or a width in coordinate units", param_hint="--sft-coord-sigma"
        )
    if train_multiple <= 0:
        raise typer.BadParameter(f"{train_multiple:g}: a positive multiple", param_hint="--train-multiple")
    s, name = confirmation_settings(s, steps, seeds)
    lrs = sft_lr_list(sft_lrs, s.seeds)
    try:
        fixed = fixed_budget(budget_from, s) | sft_sigma({"sft_coord_sigma": sft_coord_sigma})
    except ValueError as e:
        Console(stderr=True).print(f"[red]{e}", highlight=False)
        return 2
    fixed |= {"sft_lrs": list(lrs)} if lrs else {}
    name += (f"-sigma{sft_coord_sigma:g}" if sft_coord_sigma else "") + ("-sftlr" if lrs else "")
    if train_multiple != 1:  # absent otherwise: earlier confirmations' settings stay what they were
        s = replace(s, sizes=repro_data.with_train_multiple(s.sizes, train_multiple))
        fixed |= {"train_multiple": train_multiple}
        name += f"-train{train_multiple:g}x"
    work = work or Path("workspace") / (f"{name}-quick" if quick else name)
    out = out or (work / "results" if quick else Path("pipelines") / "results" / name)
    kept = carry.store_folder(store, keep, quick, out)
    return gate(s, work, out, jobs, Console(stderr=True), False, *cands, fixed=fixed, store=kept)


def confirmation_settings(s: rp.Settings, steps: int | None, seeds: str | None) -> tuple[rp.Settings, str]:
    """A confirmation gate's settings (``s`` at ``steps``, on ``seeds``) and its folder name; a
    typer.BadParameter (one usage line) where either is missing, or a seed is one the selection or
    the first gate used: a confirmation runs on fresh seeds."""
    if steps is None or seeds is None:
        raise typer.BadParameter("a confirmation gate needs --steps and --seeds", param_hint="--budget-from")
    if steps < 1:
        raise typer.BadParameter(f"{steps}: at least 1", param_hint="--steps")
    try:
        picked = tuple(int(x) for x in seeds.split(",") if x.strip())
    except ValueError:
        raise typer.BadParameter(f"{seeds!r}: a comma list of integers", param_hint="--seeds") from None
    used = sorted(set(picked) & {SELECTION_SEED, *GATE_SEEDS})
    if not picked or used:
        raise typer.BadParameter(
            f"{seeds!r}: fresh seeds only (the selection used {SELECTION_SEED}, the gate {GATE_SEEDS})",
            param_hint="--seeds",
        )
    return replace(s, steps=steps, seeds=picked), f"gate-confirm-{steps}"


def sft_lr_list(text: str | None, seeds: tuple[int, ...]) -> tuple[float, ...]:
    """``--sft-lrs`` as learning rates (() where not given); a typer.BadParameter where one is not
    a positive number, fewer than two are given, or the gate's seeds hold the selection's seed."""
    if text is None:
        return ()
    try:
        lrs = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise typer.BadParameter(
            f"{text!r}: a comma list of learning rates", param_hint="--sft-lrs"
        ) from None
    if len(lrs) < 2 or len(set(lrs)) < len(lrs) or min(lrs) <= 0:
        raise typer.BadParameter(
            f"{text!r}: two or more different positive learning rates", param_hint="--sft-lrs"
        )
    if SFT_RESELECTION_SEED in seeds:
        raise typer.BadParameter(
            f"seed {SFT_RESELECTION_SEED} is the SFT selection's: the gate's seeds must not hold it",
            param_hint="--seeds",
        )
    return lrs


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
