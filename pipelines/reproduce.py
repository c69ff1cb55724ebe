"""`make reproduce`: the paper's three claims, tested end to end on the synthetic repro_data.

    python -m pipelines.reproduce [--quick] [--out pipelines/results] [--work DIR] [--jobs N]
                                  [--seeds N] [--steps N] [--base-model PATH]

Claims (shared docs/paper.txt): (a) GRPO beats SFT on grounding; (b) curriculum ordering beats
random mixing, easy-only, hard-only and the full set from the start; (c) the multi-sample IoU
difficulty tracks real difficulty and filters noisy samples. The benchmark
(``pipelines.repro_data``) knows every sample's latent difficulty and which train labels were
corrupted, so each claim can be checked against the truth.

Steps (every one resumable: rerunning the command skips what is done; ``<work>`` defaults to
``workspace/reproduce``):

0. start    the starting model of every run, ``<work>/base``: the embedded tiny model after
            ``pretrain_steps`` of SFT on a clean corpus of other scenes (benchmark seed + 1), so
            that it has seen more than the few hundred images it was built on; or ``--base-model``.
1. curate   write the benchmark, convert every split, score the train splits with the starting
            model (G = 8, ``curate score`` under torchrun with ``--jobs`` processes), tier them by
            the model and by the heuristic, and write one manifest set per schedule (curriculum,
            random, easy-only, hard-only, full; plus the curriculum with other stage counts for
            the stage-length sweep) under ``<work>/manifests/<name>``. For claim (c) only, the same
            samples are scored again by the starting model trained ``scorer_steps`` longer.
2. train    at equal steps and equal data, one process per run, ``--jobs`` at a time: SFT and
            GRPO under each schedule, for every seed (SFT draws the curriculum run's prompts: its
            plan, seed and prompts per step, through GRPO's sampler); then the four sweeps of the paper's ablation
            (learning rate, IoU reward weight, KL coefficient, stage length) around the default,
            seed 0, curriculum schedule. Every model is evaluated greedily on the test splits
            (methods) and the val splits (sweeps: hyper-parameters are chosen on val).
3. report   ``<out>/report.md`` (claim by claim, with the numbers: S_diff and the heuristic against
            the latent difficulty and the injected corruptions, the method and sweep tables),
            ``results.json``, the tables as CSV and the curves as PNG (``pipelines.repro_report``).

``--quick`` runs the same steps on a tiny benchmark with a few optimizer steps and one seed: it
shows that the pipeline runs and the report is complete (CI runs it), not that any claim holds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import polars as pl
from rich.console import Console

from curate.workspace import Workspace, now, write_file_atomic
from pipelines import repro_data

PRETRAIN = {"refer": 300, "coda_train": 300, "coda_val": 1, "coda_test": 1, "bdd_train": 300, "bdd_val": 1,
            "bdd_test": 1}  # fmt: skip
PRETRAIN_SEED_OFFSET = 1  # the corpus seed is the benchmark's + this: other scenes, same generator
SCHEDULES = ("curriculum", "random", "easy-only", "hard-only", "full")
# the control of claim (b): the same curriculum with its tiers cut from the benchmark's true
# (latent) difficulty instead of the scorer's S_diff; same rows, same steps
ORACLE = "oracle"
METHODS = ("sft", *SCHEDULES, ORACLE)
TEST_SETS = (
    ("refcoco", "val"),
    ("refcoco", "testA"),
    ("refcoco", "testB"),
    ("coda", "test"),
    ("bdd100k", "test"),
)
VAL_SETS = (("refcoco", "val"), ("coda", "val"), ("bdd100k", "val"))


@dataclass(frozen=True)
class Settings:
    """Everything an experiment depends on (stored in results.json)."""

    quick: bool = False
    bench_seed: int = 1
    noise: float = 0.10
    sizes: dict[str, int] = field(default_factory=lambda: dict(repro_data.FULL))
    seeds: tuple[int, ...] = (0, 1, 2)
    steps: int = 120
    batch_size: int = 32  # completions per step (4 prompts x G = 8)
    group_size: int = 8
    micro_batch_size: int = 16
    max_new_tokens: int = 48
    temperature: float = 1.0
    lr: float = 2e-4  # the tiny model's scale (the paper's 5e-7 is for a 1B-parameter model)
    beta: float = 0.04
    iou_weight: float = 1.0
    format_weight: float = 1.0
    grad_var_every: int = 1  # claim (b)'s policy-gradient variance, every step (cheap at this size)
    stages: int = 3
    sft_lr: float = 2e-4
    sweeps: dict[str, tuple[float, ...]] = field(
        default_factory=lambda: {
            "lr": (5e-5, 2e-4, 8e-4),
            "iou_weight": (0.5, 1.0, 2.0),
            "beta": (0.0, 0.04, 0.4),
            "stages": (2, 3, 6),
        }
    )
    score_samples: int = 8
    eval_batch: int = 16
    # the starting model: the embedded tiny model, fine-tuned (SFT) on a separate, clean synthetic
    # corpus (its own seed, never the benchmark's images) so that it localises unseen scenes a little
    pretrain_sizes: dict[str, int] = field(default_factory=lambda: dict(PRETRAIN))
    pretrain_steps: int = 1500
    pretrain_lr: float = 1e-3
    pretrain_batch: int = 16
    pretrain_seed: int = 0  # of the SFT (sampler and torch)
    base_model: str | None = None  # a model folder or hub id to start from instead (no pre-training)
    scorer_steps: tuple[int, ...] = (1500,)  # claim (c) also scored by the base trained this much longer

    @property
    def prompts_per_step(self) -> int:
        return self.batch_size // self.group_size


FULL = Settings()
QUICK = Settings(
    quick=True, sizes=dict(repro_data.QUICK), seeds=(0,), steps=8, micro_batch_size=16,
    pretrain_sizes=dict(repro_data.QUICK), pretrain_steps=4, scorer_steps=(4,),
)  # fmt: skip


# ----------------------------------------------------------------------------------------------
# 1. curate


def _convert(ws: Workspace, entries: dict[str, dict[str, Any]]) -> dict[str, dict[str, int]]:
    from pipelines.curate_sample import convert_entries

    return {
        name: {k: dict(v) for k, v in result.counts.items() if v["in"]}
        for name, result in convert_entries(ws, entries)
    }


def _pretrain_examples(work: Path, s: Settings) -> list:
    """The clean pre-training corpus (written and converted once; a rerun finds it)."""
    from train.data import from_workspace

    ws = Workspace(work / "pretrain" / "ws")
    data = work / "pretrain" / "data"
    entries = repro_data.write_benchmark(
        data, s.bench_seed + PRETRAIN_SEED_OFFSET, noise=0.0, sizes=s.pretrain_sizes
    )
    if not ws.db_path.exists():
        _convert(ws, entries)
    return [
        e
        for d in ("refcoco", "refcoco+", "refcocog", "coda", "bdd100k")
        for e in from_workspace(ws, d, "train")
    ]


def _sft_model(
    work: Path, s: Settings, dest: Path, start: str, steps: int, what: str, console: Console
) -> Path:
    """SFT ``start`` for ``steps`` on the pre-training corpus into ``dest`` (atomic: a folder
    appears complete or not at all; a finished one is reused)."""
    from train.sft import SFTConfig, train_sft

    if (dest / "config.json").is_file():
        return dest
    t0 = time.perf_counter()
    examples = _pretrain_examples(work, s)
    tmp = dest.with_name(f".{dest.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    cfg = SFTConfig(
        model=start, out=str(tmp), steps=steps, batch_size=s.pretrain_batch, lr=s.pretrain_lr,
        seed=s.pretrain_seed, log_every=max(1, steps // 10),
    )  # fmt: skip
    console.print(
        f"{what}: SFT of {start} for {steps} steps on {len(examples)} clean samples of other scenes ..."
    )
    train_sft(examples, cfg, log=lambda m: console.print(m, highlight=False))
    (tmp / "pretrain.json").write_text(
        json.dumps({"from": start, "examples": len(examples), **asdict(cfg)}, indent=1) + "\n"
    )
    os.replace(tmp, dest)
    record(work, what, time.perf_counter() - t0)
    console.print(f"{what} ready in {time.perf_counter() - t0:.0f} s: {dest}", highlight=False)
    return dest


def base_model(work: Path, s: Settings, console: Console) -> Path:
    """The starting model of every run: ``--base-model``, or the embedded tiny model after
    ``pretrain_steps`` of SFT on a clean corpus of other scenes, in ``<work>/base``."""
    if s.base_model:
        return Path(s.base_model)
    return _sft_model(work, s, work / "base", "tiny", s.pretrain_steps, "pretrain", console)


def stronger_scorers(work: Path, s: Settings, console: Console) -> dict[str, Path]:
    """Claim (c)'s dose-response check: the starting model trained ``k`` more SFT steps on the same
    corpus, for each ``k`` of ``scorer_steps``; these only score (the curriculum uses the base)."""
    if s.base_model:
        return {}
    base = str(work / "base")
    return {
        f"+{k} SFT steps": _sft_model(work, s, work / f"scorer-plus{k}", base, k, f"scorer +{k}", console)
        for k in s.scorer_steps
    }


def record(work: Path, phase: str, seconds: float) -> list[dict[str, Any]]:
    """Append a phase's wall time to ``<work>/timings.json`` (one entry per invocation and phase:
    a resumed reproduction reports the time of every invocation that made it); returns them all."""
    path = work / "timings.json"
    rows = json.loads(path.read_text()) if path.exists() else []
    rows.append({"phase": phase, "seconds": round(seconds, 1), "at": now().isoformat(timespec="seconds")})
    _write_json(path, rows)
    return rows


def model_path(work: Path, s: Settings) -> str:
    """What every run starts from: ``--base-model``, or the pre-trained ``<work>/base``."""
    return s.base_model or str(work / "base")


def _manifest_dir(work: Path, name: str) -> Path:
    return work / "manifests" / name


def score_train(work: Path, s: Settings, n_procs: int, console: Console, model: str, run_id: str) -> str:
    """`curate score` of every train split with ``model``, G answers each; with more than one
    process under torchrun (the scorer deals its parts out by RANK / WORLD_SIZE)."""
    args = ["-m", "curate.cli", "score", "-w", str(work / "ws"), "--samples", str(s.score_samples),
            "--split", "train", "--model", model, "--run-id", run_id]  # fmt: skip
    launcher = [sys.executable]
    if n_procs > 1:
        launcher += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n_procs)]
    cmd = launcher + args
    console.print(f"scoring the train splits: {' '.join(cmd[1:])}", highlight=False, soft_wrap=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"curate score exited with {done.returncode}")
    return run_id


def curate(work: Path, s: Settings, n_procs: int, console: Console) -> tuple[dict[str, Any], pl.DataFrame]:
    """Benchmark -> workspace -> score run -> tiers -> one manifest folder per schedule. Returns
    the curation record and the benchmark's per-sample truth (``repro_data.sample_truth``)."""
    from curate.manifest import ManifestConfig, run_manifest
    from curate.tier import TierConfig, run_tier

    ws = Workspace(work / "ws")
    t0 = time.perf_counter()
    with console.status("writing the benchmark and converting every split ..."):
        entries = repro_data.write_benchmark(work / "data", s.bench_seed, noise=s.noise, sizes=s.sizes)
        counts = _convert(ws, entries)
    truth = repro_data.sample_truth(ws, work / "data" / "latent.parquet")
    console.print(f"benchmark converted in {time.perf_counter() - t0:.1f} s", highlight=False)
    run_id = score_train(work, s, n_procs, console, model_path(work, s), f"bench-train-g{s.score_samples}")
    tiers = {by: run_tier(ws, TierConfig(by=by), run_id).summary for by in ("model", "heuristic")}
    extra_runs = {}
    t_sft = time.perf_counter()
    scorers = stronger_scorers(work, s, console)  # their SFT time is recorded as its own phase
    t_sft = time.perf_counter() - t_sft
    for label, model in scorers.items():
        rid = score_train(
            work, s, n_procs, console, str(model), f"bench-train-g{s.score_samples}-{model.name}"
        )
        for by in ("model", "heuristic"):
            run_tier(ws, TierConfig(by=by), rid)
        extra_runs[label] = rid
    grounding = max(1, s.steps // 10)  # the paper: 500 of 5,000 steps on RefCOCO first
    recompose = max(1, (s.steps - grounding) // 9)
    plans = {}

    def keep(name: str, built) -> None:  # the manifest folder of one schedule, out of ws/manifests
        dest = _manifest_dir(work, name)
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(built.out_dir, dest)
        plans[name] = {"file": str(dest / "plan.json"), "stages": [st["rows"] for st in built.plan["stages"]]}

    common = {"run_ids": (run_id,), "total_steps": s.steps, "grounding_steps": grounding,
              "recompose_every": recompose, "stages": s.stages}  # fmt: skip
    variants = {name: {"schedule": name} for name in SCHEDULES}
    for k in s.sweeps.get("stages", ()):
        if int(k) != s.stages:
            variants[f"curriculum-stages{int(k)}"] = {"schedule": "curriculum", "stages": int(k)}
    for name, extra in variants.items():
        keep(name, run_manifest(ws, ManifestConfig(**{**common, **extra})))
    keep(ORACLE, oracle_manifest(ws, ManifestConfig(**common), truth))
    console.print(f"curated in {time.perf_counter() - t0:.1f} s: score run {run_id}", highlight=False)
    done = {
        "score_run": run_id,
        "extra_score_runs": extra_runs,
        "convert": counts,
        "tiers": tiers,
        "manifests": plans,
        "seconds": time.perf_counter() - t0 - t_sft,
    }
    return done, truth


def oracle_manifest(ws: Workspace, mcfg, truth):
    """The curriculum's manifests with tiers from the latent difficulty: the rows the model's tiers
    keep (equal data), cut into easy / medium / hard at the same quantiles by ``truth.latent``
    within each dataset. Built with the manifest writer's own ``build``; nothing is written to
    the database (no fake score run appears in the tables users query)."""
    from curate.manifest import build, load_rows, write
    from curate.tier import TierConfig, assign_tiers

    with ws.connect(read_only=True) as con:
        rows, source = load_rows(con, mcfg)
    cols = rows.columns
    t = TierConfig()
    rows = (
        rows.filter(pl.col("kept"))
        .drop("tier", "rank", "s_diff")
        .join(truth.select("sample_id", pl.col("latent").alias("s_diff")), on="sample_id", how="left")
    )
    if rows["s_diff"].null_count():
        raise RuntimeError("oracle manifest: some kept rows have no latent difficulty")
    rows = assign_tiers(rows, "s_diff", t.easy, t.hard).select(cols).sort("sample_id")
    return write(ws, build(rows, mcfg, {**source, "tiers": "latent difficulty of the benchmark (oracle)"}))


# ----------------------------------------------------------------------------------------------
# 3. train: one job = one model trained and evaluated, in its own process


@dataclass(frozen=True)
class Job:
    name: str
    kind: str  # "grpo" | "sft"
    plan: str  # manifest folder name under <work>/manifests
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict)  # GRPO settings that differ from Settings
    evals: tuple[str, ...] = ("test",)


def jobs(s: Settings) -> list[Job]:
    out = []
    for seed in s.seeds:
        # SFT follows the curriculum run's plan with its seed and prompts per step: the same prompts,
        # with their labels, at every step
        out.append(
            Job(
                f"sft-s{seed}",
                "sft",
                "curriculum",
                seed,
                evals=("test", "val") if seed == s.seeds[0] else ("test",),
            )
        )
        for sched in (*SCHEDULES, ORACLE):
            evals = ("test", "val") if sched == "curriculum" and seed == s.seeds[0] else ("test",)
            out.append(Job(f"{sched}-s{seed}", "grpo", sched, seed, evals=evals))
    base = {"lr": s.lr, "iou_weight": s.iou_weight, "beta": s.beta, "stages": s.stages}
    for knob, values in s.sweeps.items():
        for v in values:
            if v == base[knob]:
                continue  # the default point is the curriculum run of the first seed
            plan = f"curriculum-stages{int(v)}" if knob == "stages" else "curriculum"
            over = {} if knob == "stages" else {knob: v}
            out.append(Job(f"sweep-{knob}-{v:g}", "grpo", plan, s.seeds[0], over, evals=("val",)))
    return out


def _examples(ws: Workspace, sets) -> list:
    """The samples of every (dataset, split) of ``sets`` that has any (a tiny --quick benchmark
    can leave a RefCOCO test split empty)."""
    from train.data import DataError, from_workspace

    out = []
    for d, sp in sets:
        try:
            out += from_workspace(ws, d, sp)
        except DataError as e:
            if "no samples" not in str(e):
                raise
    return out


def _write_json(path: Path, obj: Any) -> None:
    write_file_atomic(path, json.dumps(obj, indent=1, default=str, allow_nan=False) + "\n")


def _evaluate(backend, ws: Workspace, s: Settings, which: str, path: Path):
    """Greedy evaluation of ``backend`` on the test or val sets, written to ``path``."""
    from train.evaluate import conditions_from_workspace, evaluate

    examples = _examples(ws, TEST_SETS if which == "test" else VAL_SETS)
    res = evaluate(
        backend, examples, batch_size=s.eval_batch, max_new_tokens=s.max_new_tokens, seed=0,
        conditions=conditions_from_workspace(ws, [e.sample_id for e in examples]),
    )  # fmt: skip
    res.to_json(path)
    return res


def run_job(job: Job, s: Settings, work: Path) -> dict[str, Any]:
    """Train and evaluate one model (in a worker process); the result is also written to
    ``<work>/jobs/<name>.json``, which makes a rerun skip the job."""
    import torch

    torch.set_num_threads(1)
    from curate.models.backend import load_backend

    ws = Workspace(work / "ws")
    log_path = work / "logs" / f"{job.name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_path, "w") as logf, contextlib.redirect_stdout(logf), contextlib.redirect_stderr(logf):

        def log(msg: str) -> None:
            logf.write(f"{msg}\n")
            logf.flush()

        run_dir = ws.root / "runs" / job.name
        if job.kind == "sft":
            from train.curriculum import load_curriculum
            from train.sft import SFTConfig, train_sft

            schedule = load_curriculum(_manifest_dir(work, job.plan) / "plan.json", (), s.steps)
            cfg = SFTConfig(
                model=model_path(work, s), out=str(run_dir), steps=s.steps, batch_size=s.prompts_per_step, lr=s.sft_lr,
                seed=job.seed,
            )  # fmt: skip
            model_dir = train_sft(schedule, cfg, log=log)
        else:
            from train.grpo import checkpoints, load_config, train_grpo

            knobs = {"lr": s.lr, "iou_weight": s.iou_weight, "beta": s.beta, **job.overrides}
            cfg = load_config(
                None, model=model_path(work, s), plan=str(_manifest_dir(work, job.plan) / "plan.json"), run_id=job.name,
                runs_dir=str(ws.root / "runs"), max_steps=s.steps, batch_size=s.batch_size,
                micro_batch_size=s.micro_batch_size, group_size=s.group_size, max_new_tokens=s.max_new_tokens,
                temperature=s.temperature, format_weight=s.format_weight, seed=job.seed, grad_var_every=s.grad_var_every,
                checkpoint_every=max(1, s.steps // 4), log_every=max(1, s.steps // 10), **knobs,
            )  # fmt: skip
            resume = bool(checkpoints(run_dir)) if run_dir.is_dir() else False
            if run_dir.exists() and not resume:
                shutil.rmtree(run_dir)  # a run killed before its first checkpoint starts over
            train_grpo(cfg, resume=resume, log=log, progress=False)
            model_dir = run_dir / "model"
        train_s = time.perf_counter() - t0
        backend = load_backend(str(model_dir), batch_size=s.eval_batch)
        evals = {}
        for which in job.evals:
            path = work / "evals" / f"{job.name}-{which}.json"
            res = _evaluate(backend, ws, s, which, path)
            evals[which] = str(path)
            log(f"eval {which}: {res.overall}")
    metrics_file = run_dir / "metrics.jsonl"  # SFT and GRPO both write one
    metrics = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    out = {
        "job": asdict(job),
        "metrics": metrics,
        "evals": evals,
        "train_s": train_s,
        "total_s": time.perf_counter() - t0,
    }
    _write_json(work / "jobs" / f"{job.name}.json", out)
    return out


def base_eval(work: Path, s: Settings) -> dict[str, str]:
    """The starting model (``base_model``) on test and val: the step-0 row."""
    import torch

    torch.set_num_threads(1)
    from curate.models.backend import load_backend

    ws = Workspace(work / "ws")
    backend = None  # loaded only when an evaluation is missing (a rerun finds both)
    out = {}
    for which in ("test", "val"):
        path = work / "evals" / f"base-{which}.json"
        if not path.exists():
            if backend is None:
                backend = load_backend(model_path(work, s), batch_size=s.eval_batch)
            _evaluate(backend, ws, s, which, path)
        out[which] = str(path)
    return out


def train_all(work: Path, s: Settings, n_jobs: int, console: Console) -> dict[str, dict[str, Any]]:
    """Every job, ``n_jobs`` processes at a time; finished jobs (their json exists) are skipped."""
    import multiprocessing as mp

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    todo, results = [], {}
    for job in jobs(s):
        done = work / "jobs" / f"{job.name}.json"
        if done.exists():
            results[job.name] = json.loads(done.read_text())
        else:
            todo.append(job)
    if todo:
        ctx = mp.get_context("spawn")  # a clean interpreter per run: no torch state shared
        with (
            Progress(
                TextColumn("train + eval"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                TimeRemainingColumn(), TextColumn("{task.fields[last]}"), console=console,
            ) as bar,
            ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx, max_tasks_per_child=1) as pool,
        ):  # fmt: skip
            task = bar.add_task("jobs", total=len(todo), last="")
            futures = {pool.submit(run_job, job, s, work): job for job in todo}
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    results[job.name] = fut.result()
                except Exception as e:  # one failed run is reported, the others go on
                    first = (str(e).splitlines() or [type(e).__name__])[0]
                    results[job.name] = {"job": asdict(job), "error": f"{type(e).__name__}: {first}"}
                    console.print(
                        f"[red]job {job.name} failed: {first} (log: {work / 'logs' / job.name}.log)"
                    )
                bar.update(task, advance=1, last=job.name)
    return results


# ----------------------------------------------------------------------------------------------
# the command


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.reproduce", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny benchmark, few steps, one seed (CI)")
    ap.add_argument("--out", type=Path, default=None, help="report folder (default pipelines/results, or "
                    "workspace/reproduce-quick/results with --quick)")  # fmt: skip
    ap.add_argument(
        "--work",
        type=Path,
        default=None,
        help="data, workspace and runs (default workspace/reproduce[-quick])",
    )
    ap.add_argument("--jobs", type=int, default=max(1, min(4, os.cpu_count() or 1)), help="runs at a time")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (default 3, quick 1)")
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps per run")
    ap.add_argument("--base-model", default=None, help="start every run from this model folder or hub id "
                    "instead of pre-training the embedded tiny model (e.g. a real InternVL checkpoint on GPUs)")  # fmt: skip
    a = ap.parse_args(argv)
    s = QUICK if a.quick else FULL
    if a.seeds is not None:
        s = replace(s, seeds=tuple(range(a.seeds)))
    if a.steps is not None:
        s = replace(s, steps=a.steps)
    if a.base_model is not None:
        s = replace(s, base_model=a.base_model)
    work = a.work or Path("workspace") / ("reproduce-quick" if s.quick else "reproduce")
    out = a.out or (work / "results" if s.quick else Path("pipelines") / "results")
    console = Console(stderr=True)
    return reproduce(s, work, out, a.jobs, console)


def reproduce(s: Settings, work: Path, out: Path, n_jobs: int, console: Console) -> int:
    from pipelines import repro_report

    t0 = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    settings_file = work / "settings.json"
    mine = json.loads(json.dumps(asdict(s)))
    if settings_file.exists() and json.loads(settings_file.read_text()) != mine:
        console.print(f"[red]{work}: made with other settings; remove it or pass another --work")
        return 2
    _write_json(settings_file, mine)
    base_model(work, s, console)
    cur, truth = curate(work, s, n_jobs, console)
    truth.write_parquet(work / "truth.parquet")
    with console.status("evaluating the starting model ..."):
        base = base_eval(work, s)
    t1 = time.perf_counter()
    results = train_all(work, s, n_jobs, console)
    failed = sorted(k for k, v in results.items() if "error" in v)
    record(work, "curate", cur["seconds"])
    record(work, "train + evaluate", time.perf_counter() - t1)
    elapsed = time.perf_counter() - t0
    timings = record(work, "invocation", elapsed)
    report = repro_report.write(
        out, settings=mine, curation=cur, truth=truth, ws=Workspace(work / "ws"), base=base,
        results=results, timings=timings, jobs=n_jobs, command=" ".join(["python -m pipelines.reproduce", *sys.argv[1:]]),
    )  # fmt: skip
    console.print(f"report: {report} ({elapsed / 60:.1f} min)", highlight=False)
    if failed:
        console.print(f"[red]{len(failed)} run(s) failed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
