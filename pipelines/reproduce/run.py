"""`make reproduce`: the paper's three claims, tested end to end on the synthetic benchmark.

    python -m pipelines.reproduce [--quick] [--out pipelines/results] [--work DIR] [--jobs N]
                                  [--seeds N] [--steps N] [--base-model PATH]
                                  [--budget gate|settings] [--gate gate.json] [--methods main|...]
                                  [--store DIR | --no-keep]

The full edition trains at the budget ``make gate`` chose (``gate_settings``: its gate.json).

Claims (shared docs/paper.txt): (a) GRPO beats SFT on grounding; (b) curriculum ordering beats
random mixing, easy-only, hard-only and the full set from the start; (c) the multi-sample IoU
difficulty tracks real difficulty and filters noisy samples. The benchmark
(``pipelines.reproduce.data``) knows every sample's latent difficulty and which train labels were
corrupted, so each claim is checked against the truth.

The order of work is the paper's (Fig. 2-1); every step is resumable (a rerun skips what is done;
``<work>`` defaults to ``workspace/reproduce``):

1. data       write the benchmark and convert every split.
2. grounding  GRPO from the starting model (the embedded ``base-refer``, or ``--base-model``) on the
              RefCOCO-family train splits for ``grounding_steps``: the grounding-stage checkpoint
              that every later run starts from. An SFT run on the same prompts and steps beside it
              is claim (a)'s control on RefCOCO.
3. curate     that checkpoint scores the CODA / BDD100K train splits (G = 8, ``curate score``
              under torchrun with ``--jobs`` processes; and greedily, one answer, for cleanlab's
              side of claim (c)) and, for claim (c)'s predictive validity
              only, their test splits; tiers by the model (S_diff) and by the heuristic; one
              manifest set per compared method under ``<work>/manifests/<name>``.
4. train      at equal steps, from the grounding checkpoint, one process per run, ``--jobs`` at a
              time: the main arms first (``--methods`` cuts the rest), SFT and GRPO under each
              schedule and tiering, for every seed, then the four sweeps of the paper's ablation
              (seed 0, curriculum). Every model is evaluated
              greedily on the test splits (methods) or the val splits (sweeps).
5. report     ``<out>/report.md``, ``results.json``, ``summary.json``, tables and curves
              (``pipelines.reproduce.report`` over ``pipelines.reproduce.metrics`` and
              ``pipelines.reproduce.verdicts``).

Each finished run of the full edition is also kept in ``<out>/runs`` (``carry``: its record and
evaluations, and the grounding checkpoint's model folder), committed with the report: a new
session or clone restores every run whose key is unchanged and trains only the rest.

Over 500 lines because it holds the whole job graph in one place (settings, the five phases, the
job keys that decide what reruns): split, the order of work would have to be read across files.

``--quick`` runs the same steps on a tiny benchmark with a few optimizer steps and one seed: it
shows that the pipeline runs and the report is complete (the tests run it), not that any claim
holds; its summary.json goes to its work folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any

import polars as pl
import torch
import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from core.cli_options import job_main
from core.models.backend import EMBEDDED_HOW, embedded_folder, load_backend
from core.models.fingerprint import fingerprint_dir
from core.plan import GROUNDING
from core.workspace import Workspace, finished_score_run, now, write_file_atomic
from curate.manifest import ManifestConfig, build, load_rows, run_manifest, write
from curate.score import ScoreConfig
from curate.tier import TierConfig, assign_tiers, filter_reason, run_tier
from pipelines import curation
from pipelines.curation import convert_entries
from pipelines.reproduce import carry
from pipelines.reproduce import data as repro_data
from pipelines.reproduce import report as repro_report
from pipelines.reproduce.metrics import method_of
from train.checkpoint import checkpoints
from train.config import load_config
from train.curriculum import load_curriculum
from train.data import samples_of
from train.evaluate import conditions_from_workspace, evaluate
from train.grpo import train_grpo
from train.sft import SFTConfig, train_sft

DRIVING = ("coda", "bdd100k")
SCHEDULES = ("curriculum", "random", "easy-only", "hard-only", "full")
# the other tierings a user would choose between, each under the curriculum's schedule, from the
# same score run and the same steps: the heuristic's tiers, pass-rate tiers, the benchmark's true
# difficulty (the control), and the curriculum with the all-wrong filter on (the only one that
# trains on fewer rows: that is the filter)
ALTERNATIVES = ("heuristic", "pass-rate", "oracle", "drop-all-wrong")
ORACLE = "oracle"
# the curriculum's plan with online difficulty (`train run --curriculum online`, train/online.py):
# the same stages and mix, each slot filled from the tiers re-estimated from the run's own groups
ONLINE = "online"
METHODS = ("sft", *SCHEDULES, *ALTERNATIVES, ONLINE)
MAIN_ARMS = ("curriculum", "random", "sft")  # claims (a) and (b) rest on these: Settings.main_seeds
GROUNDING_RUN, GROUNDING_SFT = "grounding", "grounding-sft"
POOL_SEED = 0  # the draw of an untiered manifest's share of the samples (``untiered_manifest``)
TEST_SETS = (
    ("refcoco", "val"),
    ("refcoco", "testA"),
    ("refcoco", "testB"),
    ("coda", "test"),
    ("bdd100k", "test"),
)
VAL_SETS = (("refcoco", "val"), ("coda", "val"), ("bdd100k", "val"))
# what ``_evaluate`` evaluates on; "train": the driving train samples, random mixing's pool
# (``pipelines.reproduce.fit``: does an arm learn its prompts or the task?)
EVAL_SETS = {"test": TEST_SETS, "val": VAL_SETS, "train": tuple((d, "train") for d in DRIVING)}


@dataclass(frozen=True)
class Settings:
    """Everything an experiment depends on (stored in results.json)."""

    quick: bool = False
    bench_seed: int = 1
    noise: float = 0.10
    sizes: dict[str, int] = field(default_factory=lambda: dict(repro_data.FULL))
    seeds: tuple[int, ...] = (0, 1, 2)  # every compared arm
    main_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)  # the arms claims (a) and (b) rest on: MAIN_ARMS
    base_model: str = "base"  # the starting model: the embedded base, a model folder or a hub id
    grounding_steps: int = 120  # the grounding stage (GRPO on the RefCOCO family), once, shared
    steps: int = 120  # every compared run on CODA / BDD100K, from the grounding checkpoint
    batch_size: int = 32  # completions per step (4 prompts x G = 8)
    group_size: int = 8
    micro_batch_size: int = 16
    rollout_batch_size: int | None = None  # completions per generation call (None: a micro-batch)
    max_new_tokens: int | None = None  # None: the token budget of the targets (core.models.budget)
    temperature: float = 1.0
    lr: float = 2e-4  # the embedded models' scale (the paper's 5e-7 is for a 1B-parameter model)
    beta: float = 0.04
    iou_weight: float = 1.0
    format_weight: float = 1.0
    grad_var_every: int = 1  # claim (b)'s policy-gradient variance, every step (cheap at this size)
    stages: int = 3
    sft_lr: float = 2e-4
    sft_coord_sigma: float = 0.0  # SFT's soft coordinate targets (train sft --coord-sigma; 0: one-hot)
    # the four sweeps run seed 0 only: their verdicts are judged against claim (b)'s seed spread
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

    @property
    def prompts_per_step(self) -> int:
        return self.batch_size // self.group_size


# the full edition trains at the budget `make gate` chose (issue 33: the paper's order on a model
# that learns): from base-refer, 600 steps of 8 prompts x G = 8 with the gate's step shape, and the
# lr, temperature, KL beta and SFT lr its selection picked on val (``gate_settings``)
FULL = Settings(
    base_model="base-refer",
    steps=600,
    batch_size=64,
    micro_batch_size=32,
    rollout_batch_size=64,
)
GATE_RECORD = Path("pipelines") / "results" / "gate" / "gate.json"
BUDGET_KNOBS = ("lr", "temperature", "beta", "sft_lr")
# settings added after runs were kept and gate records written, with the value every earlier run
# trained with and a record without them means: a gate record may lack them (its budget reads that
# value), and they enter a job's key and a work folder's settings file only where they differ from
# it, so that the kept runs stay valid (settings_record)
LATER_SETTINGS = {"sft_coord_sigma": 0.0}


def start_fingerprint(start: str) -> str:
    """A starting model's fingerprint: its folder's (an embedded model's or a path's), else the
    hub id itself."""
    folder = embedded_folder(start) if start in EMBEDDED_HOW else Path(start)
    return fingerprint_dir(folder) if folder.is_dir() else start


def read_gate_record(path: Path, s: Settings) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the gate record at ``path``, its budget: steps, group_size and prompts_per_step as ints,
    ``BUDGET_KNOBS`` as floats), checked to be made on ``s``'s starting model: what the full
    edition (``gate_settings``) and a confirmation gate (``gate.fixed_budget``) train at. A
    ValueError naming the file where the record is missing, unreadable, or made on another
    starting model."""
    try:
        rec = json.loads(path.read_text())
        b = rec["budget"]
        budget = {k: int(b[k]) for k in ("steps", "group_size", "prompts_per_step")}
        budget |= {k: float(b[k]) for k in BUDGET_KNOBS}
        budget |= {k: float(b.get(k, v)) for k, v in LATER_SETTINGS.items()}
    except FileNotFoundError:
        raise ValueError(
            f"{path}: no gate record; run `make gate` first (the full edition trains at its budget)"
        ) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a gate record ({type(e).__name__}: {e})") from None
    mine = start_fingerprint(s.base_model)
    if rec.get("model") != mine:
        raise ValueError(
            f"{path}: the gate ran on model {str(rec.get('model'))[:12]}, this edition starts from "
            f"{s.base_model} ({mine[:12]}); rerun `make gate`"
        )
    return rec, budget


def gate_settings(s: Settings, path: Path = GATE_RECORD) -> tuple[Settings, str]:
    """``s`` at the budget ``make gate`` chose (``path``, its gate.json): its steps, prompts per
    step, G, and the lr, temperature, KL beta and SFT lr its selection picked on val; the lr sweep
    centred on the chosen lr (a quarter, itself, four times); and the gate's benchmark, where it had
    more driving train images (``gate --train-multiple``). Returns (settings, one line saying where
    they came from and whether the gate was met). A ValueError as ``read_gate_record``'s."""
    rec, b = read_gate_record(path, s)
    steps, group, prompts = b["steps"], b["group_size"], b["prompts_per_step"]
    knobs = {k: b[k] for k in (*BUDGET_KNOBS, *LATER_SETTINGS)}
    sweeps = {**s.sweeps, "lr": (knobs["lr"] / 4, knobs["lr"], knobs["lr"] * 4)}
    out = replace(s, steps=steps, group_size=group, batch_size=prompts * group, sweeps=sweeps, **knobs)
    multiple = float(rec.get("train_multiple", 1.0))
    if multiple != 1.0:  # the budget was judged on that benchmark: the edition runs on it too
        out = replace(out, sizes=repro_data.with_train_multiple(s.sizes, multiple))
    met = {True: "met", False: "NOT met"}.get(rec.get("passed"), "not judged yet (--select-only)")
    arms = rec.get("arms") or {}
    if arms:  # the gains the gate measured, against its bar
        met += (
            " (driving val mIoU gain "
            + ", ".join(
                f"{k.upper()} {100 * a['gain']:+.1f} ± {100 * a['se']:.1f} SE"
                for k, a in sorted(arms.items())
            )
            + f"; bar {100 * rec['rule']['min_gain']:g} points and {rec['rule']['z']:g} SE)"
        )
    line = (
        f"budget from {path}: {steps} steps x {prompts} prompts (G = {group}), "
        + ", ".join(f"{k} {v:g}" for k, v in knobs.items())
        + (f", on {multiple:g} x the driving train images" if multiple != 1.0 else "")
        + f"; the gate was {met}"
    )
    return out, line


# the quick run shows that every phase runs and the report is complete, not that a claim holds: it
# starts from the 1.5M-parameter tiny model (8x faster a step than base) and sweeps one value beside
# each default
QUICK = Settings(
    quick=True,
    sizes=dict(repro_data.QUICK),
    seeds=(0,),
    main_seeds=(0,),
    base_model="tiny",
    grounding_steps=4,
    steps=8,
    micro_batch_size=16,
    sweeps={"lr": (5e-5, 2e-4), "iou_weight": (1.0, 2.0), "beta": (0.0, 0.04), "stages": (2, 3)},
)


def _write_json(path: Path, obj: Any) -> None:
    write_file_atomic(path, json.dumps(obj, indent=1, default=str, allow_nan=False) + "\n")


def record(work: Path, phase: str, seconds: float) -> list[dict[str, Any]]:
    """Append a phase's wall time to ``<work>/timings.json`` (one entry per invocation and phase:
    a resumed reproduction reports the time of every invocation that made it); returns them all."""
    path = work / "timings.json"
    rows = json.loads(path.read_text()) if path.exists() else []
    rows.append({"phase": phase, "seconds": round(seconds, 1), "at": now().isoformat(timespec="seconds")})
    _write_json(path, rows)
    return rows


def _manifest_dir(work: Path, name: str) -> Path:
    return work / "manifests" / name


def _keep(work: Path, name: str, built) -> dict[str, Any]:
    """Copy the manifest folder just written into ``<work>/manifests/<name>``."""
    dest = _manifest_dir(work, name)
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(built.out_dir, dest)
    return {"file": str(dest / "plan.json"), "stages": [st.rows for st in built.plan.stages]}


# ----------------------------------------------------------------------------------------------
# 1. data


def _convert(ws: Workspace, entries: dict[str, dict[str, Any]]) -> dict[str, dict[str, int]]:
    return {
        name: {k: dict(v) for k, v in result.counts.items() if v["in"]}
        for name, result in convert_entries(ws, entries)
    }


def prepare(work: Path, s: Settings, console: Console) -> tuple[dict[str, Any], pl.DataFrame]:
    """The benchmark, converted into ``<work>/ws``, and its per-sample truth."""
    ws = Workspace(work / "ws")
    with console.status("writing the benchmark and converting every split ..."):
        entries = repro_data.write_benchmark(work / "data", s.bench_seed, noise=s.noise, sizes=s.sizes)
        counts = _convert(ws, entries)
    truth = repro_data.sample_truth(ws, work / "data" / "latent.parquet")
    truth.write_parquet(work / "truth.parquet")
    return counts, truth


# ----------------------------------------------------------------------------------------------
# 2. the grounding stage


def untiered_manifest(
    work: Path,
    name: str,
    datasets: tuple[str, ...],
    primary: str,
    steps: int,
    note: str,
    fraction: float = 1.0,
    ws: Workspace | None = None,
) -> dict[str, Any]:
    """Every train sample of ``datasets``, one stage of ``steps``, through the manifest writer's own
    ``build``, with nothing tiered (every row kept, in one pool per dataset; ``primary`` takes the
    primary share of the draws); kept under ``<work>/manifests/<name>``. ``fraction`` < 1: only that
    share of each dataset's samples (rounded), drawn with ``POOL_SEED``, in their order. ``ws``: the
    workspace the samples come from (default ``<work>/ws``)."""
    ws = ws or Workspace(work / "ws")
    rows = pl.DataFrame([asdict(e) for e in samples_of(ws, [(d, "train") for d in datasets])])
    if fraction < 1.0:
        drawn = pl.int_range(pl.len()).shuffle(seed=POOL_SEED).over("dataset")
        rows = rows.filter(drawn < (pl.len().over("dataset") * fraction).round())
    rows = rows.with_columns(
        tier=pl.lit("medium"),
        s_diff=pl.lit(0.5),
        kept=pl.lit(True),
        filter_reason=pl.lit(None, pl.String),
        pool=pl.col("dataset"),
        rank=(pl.int_range(pl.len()).over("dataset") + 1).cast(pl.Int64),
    ).drop("stage", "weight")
    cfg = ManifestConfig(
        schedule="full",
        stages=1,
        datasets=datasets,
        grounding_datasets=(),
        grounding_steps=0,
        primary=primary,
        total_steps=steps,
        recompose_every=steps,
    )
    return _keep(work, name, write(ws, build(rows, cfg, {"tiers": note})))


def grounding_manifest(work: Path, s: Settings) -> dict[str, Any]:
    """The grounding stage's manifest: every RefCOCO-family train sample (nothing is scored before
    the grounding stage, so nothing is tiered), RefCOCO taking the primary share."""
    note = "none: the grounding stage comes before any scoring (every train sample kept)"
    return untiered_manifest(work, GROUNDING_RUN, GROUNDING, "refcoco", s.grounding_steps, note)


def grounding_model(work: Path) -> Path:
    """The grounding-stage checkpoint every compared run starts from."""
    return work / "ws" / "runs" / GROUNDING_RUN / "model"


# ----------------------------------------------------------------------------------------------
# 3. curate: the grounding checkpoint scores CODA / BDD100K, tiers, manifests


SCORE_TEMPERATURE = 1.0  # the scorer's G answers, whatever temperature the compared runs sample at


def score_split(
    work: Path,
    s: Settings,
    n_procs: int,
    console: Console,
    model: str,
    dataset: str,
    split: str,
    greedy: bool = False,
) -> str:
    """`curate score` of one dataset's split with ``model``, G answers each (``greedy``: one answer
    at temperature 0, what cleanlab reads beside the G answers); with more than one process under
    torchrun (the scorer deals its parts out by RANK / WORLD_SIZE)."""
    run_id = f"bench-{dataset}-{split}-" + ("greedy" if greedy else f"g{s.score_samples}")
    ws = Workspace(work / "ws")
    with ws.connect(read_only=True) as con:
        if finished_score_run(con, run_id) is not None:
            return run_id  # a rerun: the split is scored already (no scorer processes started)
    g, temperature = (1, 0.0) if greedy else (s.score_samples, SCORE_TEMPERATURE)
    cfg = ScoreConfig(
        model=model, n_samples=g, temperature=temperature, dataset=dataset, split=split, run_id=run_id
    )
    console.print(
        f"scoring {dataset}/{split}{' greedily' if greedy else ''} ({n_procs} processes)", highlight=False
    )
    curation.score_all(ws, console, model, [cfg], n_procs)
    return run_id


def _retiered(ws: Workspace, mcfg: ManifestConfig, how: str, truth: pl.DataFrame) -> Any:
    """The curriculum's manifests with other tiers, built with the manifest writer's own ``build``;
    nothing is written to the database (no fake score run appears in the tables users query).

    ``oracle``: the rows the model's tiers keep, cut at the same quantiles by the latent difficulty;
    ``pass-rate``: the same rows cut by 1 - (share of the G answers with IoU >= 0.5);
    ``drop-all-wrong``: the model's tiers with the all-wrong filter on (``TierConfig.drop_all_wrong``,
    the same rule ``curate tier --drop-all-wrong`` applies), recut over the rows it keeps."""
    t = TierConfig(drop_all_wrong=how == "drop-all-wrong")
    with ws.connect(read_only=True) as con:
        rows, source = load_rows(con, mcfg)
        run_ids = [r["run_id"] for r in source["score_runs"]]
        stats = pl.from_arrow(
            con.sql(
                "SELECT t.sample_id, p.n_answers, p.parsed_share, t.iou_min, t.consensus, t.confidence, "
                "t.reward_std, s.iou_max, s.label_quality, p.pass_rate FROM tiers t JOIN scores s USING (run_id, sample_id) "
                "JOIN (SELECT run_id, sample_id, count(*) AS n_answers, avg(parsed_ok::DOUBLE) AS parsed_share, "
                "avg((coalesce(iou, 0) >= 0.5)::DOUBLE) AS pass_rate FROM rollouts "
                "WHERE run_id IN (SELECT unnest($runs)) GROUP BY ALL) p "
                "USING (run_id, sample_id) WHERE t.scorer = 'model' AND t.run_id IN (SELECT unnest($runs))",
                params={"runs": run_ids},
            ).to_arrow_table()
        )
    cols = rows.columns
    if how == "drop-all-wrong":
        rows = rows.join(stats, on="sample_id", how="left").with_columns(
            filter_reason(t).alias("filter_reason")
        )
        rows = rows.with_columns(kept=pl.col("filter_reason").is_null())
        what = "the model's S_diff, with the all-wrong filter on"
    else:
        if how == ORACLE:
            key, what = truth.select("sample_id", pl.col("latent").alias("_d")), "latent difficulty (oracle)"
        else:
            key, what = stats.select("sample_id", (1 - pl.col("pass_rate")).alias("_d")), "1 - pass rate"
        rows = rows.filter(pl.col("kept")).join(key, on="sample_id", how="left")
        if rows["_d"].null_count():
            raise RuntimeError(f"{how} manifest: some kept rows have no difficulty")
        rows = rows.with_columns(s_diff=pl.col("_d"))
    rows = assign_tiers(rows.drop("tier", "rank"), "s_diff", t.easy, t.hard).select(cols).sort("sample_id")
    return write(ws, build(rows, mcfg, {**source, "tiers": what}))


def curate(work: Path, s: Settings, n_procs: int, console: Console, truth: pl.DataFrame) -> dict[str, Any]:
    """Score run per driving split -> tiers -> one manifest folder per compared method."""
    ws = Workspace(work / "ws")
    t0 = time.perf_counter()
    scorer = str(grounding_model(work))
    # the greedy answers first: every selection by "the latest run" then reads the G answers
    greedy_runs = tuple(
        score_split(work, s, n_procs, console, scorer, d, "train", greedy=True) for d in DRIVING
    )
    train_runs = tuple(score_split(work, s, n_procs, console, scorer, d, "train") for d in DRIVING)
    test_runs = tuple(score_split(work, s, n_procs, console, scorer, d, "test") for d in DRIVING)
    tiers = {
        run_id: {by: run_tier(ws, TierConfig(by=by), run_id).summary for by in ("model", "heuristic")}
        for run_id in train_runs + test_runs
    }
    recompose = max(1, s.steps // 9)
    common = {
        "run_ids": train_runs,
        "total_steps": s.steps,
        "grounding_steps": 0,
        "recompose_every": recompose,
        "stages": s.stages,
    }
    plans = {}
    variants = {name: {"schedule": name} for name in SCHEDULES}
    variants["heuristic"] = {"schedule": "curriculum", "by": "heuristic"}
    for k in s.sweeps.get("stages", ()):
        if int(k) != s.stages:
            variants[f"curriculum-stages{int(k)}"] = {"schedule": "curriculum", "stages": int(k)}
    for name, extra in variants.items():
        plans[name] = _keep(work, name, run_manifest(ws, ManifestConfig(**{**common, **extra})))
    for how in ("pass-rate", ORACLE, "drop-all-wrong"):
        plans[how] = _keep(work, how, _retiered(ws, ManifestConfig(**common), how, truth))
    seconds = time.perf_counter() - t0
    console.print(
        f"curated in {seconds:.1f} s: score runs {', '.join(greedy_runs + train_runs + test_runs)}",
        highlight=False,
    )
    return {
        "scorer": scorer,
        "score_temperature": SCORE_TEMPERATURE,
        "score_runs": {"train": list(train_runs), "test": list(test_runs), "greedy": list(greedy_runs)},
        "tiers": tiers,
        "manifests": plans,
        "seconds": seconds,
    }


# ----------------------------------------------------------------------------------------------
# 4. train: one job = one model trained and evaluated, in its own process


@dataclass(frozen=True)
class Job:
    name: str
    kind: str  # "grpo" | "sft"
    plan: str  # manifest folder name under <work>/manifests
    seed: int
    overrides: dict[str, Any] = field(default_factory=dict)  # GRPO settings that differ from Settings
    evals: tuple[str, ...] = ("test",)
    start: str = GROUNDING_RUN  # "base" (the grounding stage) or the grounding checkpoint


# the grounding stage's own knobs: what every edition's and the gate's grounding stage trained with.
# The budget the gate chose (gate_settings) is the compared runs', never the stage they start from.
GROUNDING_KNOBS = {"lr": 2e-4, "beta": 0.04, "temperature": 1.0, "sft_lr": 2e-4, "sft_coord_sigma": 0.0}
SFT_KNOBS = ("sft_lr", "sft_coord_sigma")


def grounding_jobs(s: Settings) -> list[Job]:
    """The grounding stage (its checkpoint starts every other run) and its SFT control, at
    ``GROUNDING_KNOBS`` (as overrides only where ``s`` holds other values, so that their job keys
    stay those of the runs made before the knobs were pinned)."""
    first = s.seeds[0]
    pinned = {k: v for k, v in GROUNDING_KNOBS.items() if getattr(s, k) != v}
    grpo = {k: v for k, v in pinned.items() if k not in SFT_KNOBS}
    sft = {k: v for k, v in pinned.items() if k in SFT_KNOBS}
    return [
        Job(GROUNDING_RUN, "grpo", GROUNDING_RUN, first, grpo, evals=("test", "val"), start="base"),
        Job(GROUNDING_SFT, "sft", GROUNDING_RUN, first, sft, evals=("test",), start="base"),
    ]


def jobs(s: Settings) -> list[Job]:
    """Every run on CODA / BDD100K, in the order they run: the main arms (``MAIN_ARMS``: the runs
    claims (a) and (b) rest on) for every main seed first, so that a reproduction stopped part-way
    has those; then the other methods for every seed; then the sweeps (seed 0)."""
    main, rest = [], []
    first = s.seeds[0]
    for seed in sorted(set(s.seeds) | set(s.main_seeds)):
        # SFT follows the curriculum run's plan with its seed and prompts per step: the same prompts,
        # with their labels, at every step
        both = ("test", "val") if seed == first else ("test",)
        if seed in s.main_seeds:
            main.append(Job(f"sft-s{seed}", "sft", "curriculum", seed, evals=both))
        for meth in (*SCHEDULES, *ALTERNATIVES):
            if seed not in (s.main_seeds if meth in MAIN_ARMS else s.seeds):
                continue
            job = Job(
                f"{meth}-s{seed}", "grpo", meth, seed, evals=both if meth == "curriculum" else ("test",)
            )
            (main if meth in MAIN_ARMS else rest).append(job)
        if seed in s.seeds:  # re-tiered as often as the plan recomposes its mix (curate's recompose_every)
            online = {"curriculum": "online", "retier_every": max(1, s.steps // 9), "record_rollouts": True}
            rest.append(Job(f"{ONLINE}-s{seed}", "grpo", "curriculum", seed, online))
    out = main + rest
    default = {"lr": s.lr, "iou_weight": s.iou_weight, "beta": s.beta, "stages": s.stages}
    for knob, values in s.sweeps.items():
        for v in values:
            if v == default[knob]:
                continue  # the default point is the curriculum run of the first seed
            plan = f"curriculum-stages{int(v)}" if knob == "stages" else "curriculum"
            over = {} if knob == "stages" else {knob: v}
            out.append(Job(f"sweep-{knob}-{v:g}", "grpo", plan, first, over, evals=("val",)))
    return out


SWEEPS = "sweeps"  # --methods: the four sweeps
METHOD_GROUPS = {"main": MAIN_ARMS, "all": (*METHODS, SWEEPS)}


def parse_methods(text: str | None) -> tuple[str, ...] | None:
    """``--methods``: a comma list of METHODS, ``sweeps``, ``main`` (MAIN_ARMS) or ``all``; None: all.
    A ValueError naming what is unknown."""
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in (*METHODS, SWEEPS, *METHOD_GROUPS)]
    if unknown or not names:
        raise ValueError(
            f"{', '.join(unknown) or repr(text)}: not a method (choose from {', '.join((*METHOD_GROUPS, *METHODS, SWEEPS))})"
        )
    return tuple(dict.fromkeys(m for n in names for m in METHOD_GROUPS.get(n, (n,))))


def pick_jobs(s: Settings, methods: Sequence[str] | None = None) -> list[Job]:
    """``jobs(s)`` of ``methods`` (``parse_methods``; None: every job): a reproduction cut to the
    arms a CPU budget allows, which the report then shows as missing elsewhere."""
    if methods is None:
        return jobs(s)
    return [j for j in jobs(s) if (SWEEPS if j.name.startswith("sweep-") else method_of(j.name)) in methods]


def _start(work: Path, s: Settings, job: Job) -> str:
    return s.base_model if job.start == "base" else str(grounding_model(work))


def _evaluate(backend, ws: Workspace, s: Settings, which: str, path: Path):
    """Greedy evaluation of ``backend`` on the test, val or driving train sets (``EVAL_SETS``),
    written to ``path``."""
    examples = samples_of(ws, EVAL_SETS[which])
    res = evaluate(
        backend,
        examples,
        batch_size=s.eval_batch,
        max_new_tokens=s.max_new_tokens,
        seed=0,
        conditions=conditions_from_workspace(ws, [e.sample_id for e in examples]),
    )
    res.to_json(path)
    return res


# settings that decide which jobs exist, not what any one job does
_NOT_IN_JOB_KEY = ("seeds", "main_seeds", "sweeps")


def settings_from_record(raw: dict[str, Any]) -> Settings:
    """The Settings a work folder's settings file holds (``settings_record``), lists read as tuples."""
    return Settings(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})


def settings_record(s: Settings) -> dict[str, Any]:
    """``s`` as a dict, without the settings added later (``LATER_SETTINGS``) where they hold the
    value every earlier run had: what job keys and a work folder's settings file compare."""
    return {k: v for k, v in asdict(s).items() if not (k in LATER_SETTINGS and v == LATER_SETTINGS[k])}


def job_key(work: Path, s: Settings, job: Job, cache: dict | None = None) -> str:
    """What a job's result depends on: the job, the settings, its starting model's fingerprint and
    its manifest folder's bytes. A finished job is reused only while its key is the same; a new
    base model, a rescored tier or a changed setting reruns it (``train_all``). ``cache``: the
    fingerprints and manifest hashes already taken in this pass (many jobs share a start and a plan)."""
    cache = {} if cache is None else cache
    start = _start(work, s, job)
    if ("start", start) not in cache:
        cache["start", start] = start_fingerprint(start)
    if ("plan", job.plan) not in cache:
        cache["plan", job.plan] = _manifests_hash(_manifest_dir(work, job.plan), work)
    key = {
        "job": asdict(job),
        "settings": {k: v for k, v in settings_record(s).items() if k not in _NOT_IN_JOB_KEY},
        "start": cache["start", start],
        "manifests": cache["plan", job.plan],
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _plan_content(x: Any) -> Any:
    """A plan.json without what says when its inputs were made (every ``*_at`` key, at any depth)
    or which bytes its files hold (``sha256``: the rows stand in for them)."""
    if isinstance(x, dict):
        return {k: _plan_content(v) for k, v in x.items() if not k.endswith("_at") and k != "sha256"}
    return [_plan_content(v) for v in x] if isinstance(x, list) else x


def _manifests_hash(folder: Path, work: Path) -> str:
    """sha256 of a manifest folder's content, wherever ``work`` lies and whenever it was written:
    the rows of each manifest and plan.json (``_plan_content``), with the work folder's prefix cut
    from their paths (image paths and the scorer's model path are absolute). So a run kept in the
    store (``carry``) is reused by a clone elsewhere or by the next session."""
    prefix = str(work.resolve()) + os.sep
    h = hashlib.sha256(b"manifests-v2\0")
    for f in sorted(p for p in folder.rglob("*") if p.is_file()):
        if f.suffix == ".parquet":
            rows = pl.read_parquet(f).with_columns(
                pl.col(pl.String).str.replace_all(prefix, "", literal=True)
            )
            data = rows.write_json().encode()
        elif f.name == "plan.json":
            plan = _plan_content(json.loads(f.read_bytes()))
            data = json.dumps(plan, sort_keys=True).replace(prefix, "").encode()
        else:
            data = f.read_bytes()
        h.update(f.name.encode() + b"\0" + data)
    return h.hexdigest()


def run_job(job: Job, s: Settings, work: Path, key: str | None = None) -> dict[str, Any]:
    """Train and evaluate one model (in a worker process); the result is also written to
    ``<work>/jobs/<name>.json``, which makes a rerun skip the job."""
    torch.set_num_threads(1)
    ws = Workspace(work / "ws")
    log_path = work / "logs" / f"{job.name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    steps = s.grounding_steps if job.plan == GROUNDING_RUN else s.steps
    t0 = time.perf_counter()
    with open(log_path, "w") as logf, contextlib.redirect_stdout(logf), contextlib.redirect_stderr(logf):

        def log(msg: str) -> None:
            logf.write(f"{msg}\n")
            logf.flush()

        run_dir = ws.root / "runs" / job.name
        key, key_file = key or job_key(work, s, job), work / "jobs" / f"{job.name}.key"
        if run_dir.exists() and (not key_file.is_file() or key_file.read_text() != key):
            shutil.rmtree(run_dir)  # checkpoints of a run with another start, data or config
        write_file_atomic(key_file, key)
        plan = _manifest_dir(work, job.plan) / "plan.json"
        if job.kind == "sft":
            schedule = load_curriculum(plan, (), steps)
            cfg = SFTConfig(
                model=_start(work, s, job),
                out=str(run_dir),
                steps=steps,
                batch_size=s.prompts_per_step,
                lr=job.overrides.get("sft_lr", s.sft_lr),
                seed=job.seed,
                coord_sigma=job.overrides.get("sft_coord_sigma", s.sft_coord_sigma),
                snapshot_every=max(1, steps // 4),  # GRPO's checkpoints' cadence: the gate's val curves
            )
            model_dir = train_sft(schedule, cfg, log=log, overwrite=True)  # a rerun trains the job again
        else:
            # the workspace's train_rollouts table is kept by the online arm only: many runs at a time
            # would take turns at the database's one writer for rows no report reads
            knobs = {"lr": s.lr, "iou_weight": s.iou_weight, "beta": s.beta, "record_rollouts": False}
            knobs |= job.overrides
            temperature = knobs.pop("temperature", s.temperature)
            cfg = load_config(
                None,
                model=_start(work, s, job),
                plan=str(plan),
                run_id=job.name,
                runs_dir=str(ws.root / "runs"),
                max_steps=steps,
                batch_size=s.batch_size,
                micro_batch_size=s.micro_batch_size,
                rollout_batch_size=s.rollout_batch_size,
                group_size=s.group_size,
                max_new_tokens=s.max_new_tokens,
                temperature=temperature,
                format_weight=s.format_weight,
                seed=job.seed,
                grad_var_every=s.grad_var_every,
                checkpoint_every=max(1, steps // 4),
                log_every=max(1, steps // 10),
                **knobs,
            )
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
        "key": key,
        "finished_at": now().isoformat(timespec="seconds"),
        "metrics": metrics,
        "evals": evals,
        "train_s": train_s,
        "total_s": time.perf_counter() - t0,
    }
    _write_json(work / "jobs" / f"{job.name}.json", out)
    return out


def base_eval(work: Path, s: Settings) -> dict[str, str]:
    """The starting model on test and val: the step-0 row."""
    torch.set_num_threads(1)
    ws = Workspace(work / "ws")
    backend = None  # loaded only when an evaluation is missing (a rerun finds both)
    out = {}
    for which in ("test", "val"):
        path = work / "evals" / f"base-{which}.json"
        if not path.exists():
            if backend is None:
                backend = load_backend(s.base_model, batch_size=s.eval_batch)
            _evaluate(backend, ws, s, which, path)
        out[which] = str(path)
    return out


def _kept_model(work: Path, job: Job) -> Path | None:
    """The model folder a store keeps with a job's bundle: the grounding checkpoint's only (every
    compared run starts from it, and their keys hold its fingerprint)."""
    return grounding_model(work) if job.name == GROUNDING_RUN else None


def _store_run(work: Path, store: Path, job: Job, key: str | None, console: Console) -> None:
    """Keep a finished job of ``work`` in ``store`` (``carry.save``), unless ``key`` is given and
    the store already holds it under that key; a failure is one line, the run stays in ``work``."""
    try:
        model = _kept_model(work, job)
        if key is not None:
            kept = carry.read(store, job.name)
            if kept is not None and kept["record"]["key"] == key:
                if model is None or carry.model_path(store, job.name).is_dir():
                    return
        carry.save(work, store, job.name, model)
    except (OSError, ValueError) as e:
        console.print(f"[red]{job.name}: not kept in {store}: {e}")


def train_all(
    work: Path,
    s: Settings,
    todo_jobs: list[Job],
    n_jobs: int,
    console: Console,
    phase: str,
    store: Path | None = None,
) -> dict[str, dict[str, Any]]:
    """``todo_jobs``, ``n_jobs`` processes at a time; a finished job whose ``job_key`` is unchanged is
    reused (marked ``reused``), any other runs (again). With ``store`` (``carry``), a job not
    finished in ``work`` is first restored from the store where it was kept under the same key, and
    each job that finishes is kept there, so that another session or clone reuses it.
    Each finished job records the wall time since the last one under ``phase`` in ``timings.json``,
    so an invocation stopped midway still accounts for the runs it finished."""
    todo, results, cache = [], {}, {}
    keys = {}
    for job in todo_jobs:
        keys[job.name] = job_key(work, s, job, cache)
        done = work / "jobs" / f"{job.name}.json"
        prev = json.loads(done.read_text()) if done.exists() else None
        if store is not None and (prev is None or prev.get("key") != keys[job.name]):
            try:
                prev = carry.restore(work, store, job.name, keys[job.name], _kept_model(work, job)) or prev
            except ValueError as e:  # a damaged bundle: the job runs, and its new bundle replaces it
                console.print(f"[red]{e}; {job.name} runs again")
        if prev is not None and prev.get("key") == keys[job.name]:
            results[job.name] = prev | {"reused": True}
            if store is not None and not prev.get("carried"):
                _store_run(work, store, job, keys[job.name], console)  # one finished before the store had it
            continue
        if prev is not None:
            console.print(f"{job.name}: its start, data or config changed since it ran: it runs again")
        todo.append(job)
    if not todo:
        return results
    ctx = mp.get_context("spawn")  # a clean interpreter per run: no torch state shared
    columns = (
        TextColumn(phase),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[last]}"),
    )
    with (
        Progress(*columns, console=console) as bar,
        ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx, max_tasks_per_child=1) as pool,
    ):
        task = bar.add_task("jobs", total=len(todo), last="")
        futures = {pool.submit(run_job, job, s, work, keys[job.name]): job for job in todo}
        mark = time.perf_counter()
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                results[job.name] = fut.result()
            except Exception as e:  # one failed run is reported, the others go on
                first = (str(e).splitlines() or [type(e).__name__])[0]
                results[job.name] = {"job": asdict(job), "error": f"{type(e).__name__}: {first}"}
                console.print(f"[red]job {job.name} failed: {first} (log: {work / 'logs' / job.name}.log)")
            if store is not None and "error" not in results[job.name]:
                _store_run(work, store, job, None, console)
            bar.update(task, advance=1, last=job.name)
            record(work, phase, time.perf_counter() - mark)
            mark = time.perf_counter()
    return results


# ----------------------------------------------------------------------------------------------
# the command


def reproduce(
    s: Settings,
    work: Path,
    out: Path,
    n_jobs: int,
    console: Console,
    methods: Sequence[str] | None = None,
    budget_source: str | None = None,
    store: Path | None = None,
) -> int:
    """The five phases into ``work`` and the report into ``out``; with ``store``, finished runs
    are restored from and kept in it (``carry``): what lets a full edition span sessions."""
    t0 = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    settings_file = work / "settings.json"
    mine = json.loads(json.dumps(settings_record(s)))
    if settings_file.exists() and json.loads(settings_file.read_text()) != mine:
        console.print(f"[red]{work}: made with other settings; remove it or pass another --work")
        return 2
    _write_json(settings_file, mine)
    t = time.perf_counter()
    counts, truth = prepare(work, s, console)
    record(work, "data", time.perf_counter() - t)
    grounding_manifest(work, s)
    results = train_all(work, s, grounding_jobs(s), n_jobs, console, "grounding stage", store)
    if "error" in results[GROUNDING_RUN]:
        console.print(f"[red]the grounding stage failed: {results[GROUNDING_RUN]['error']}")
        return 1
    cur = curate(work, s, n_jobs, console, truth)
    cur["convert"] = counts
    record(work, "curate", cur["seconds"])
    with console.status("evaluating the starting model ..."):
        base = base_eval(work, s)
    results |= train_all(work, s, pick_jobs(s, methods), n_jobs, console, "train + evaluate", store)
    failed = sorted(k for k, v in results.items() if "error" in v)
    elapsed = time.perf_counter() - t0
    timings = record(work, "invocation", elapsed)
    report = repro_report.write(
        out,
        summary_dir=work if s.quick else out,
        settings=mine,
        curation=cur,
        truth=truth,
        ws=Workspace(work / "ws"),
        base=base,
        results=results,
        timings=timings,
        jobs=n_jobs,
        command=" ".join(["python -m pipelines.reproduce", *sys.argv[1:]]),
        budget_source=budget_source,
        methods=METHODS,
    )
    console.print(f"report: {report} ({elapsed / 60:.1f} min)", highlight=False)
    if failed:
        console.print(f"[red]{len(failed)} run(s) failed: {', '.join(failed)}")
        return 1
    return 0


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])

# --store / --keep, of this command and of the gate's (carry.store_folder decides the default)
StoreOption = Annotated[
    Path | None,
    typer.Option(
        help="finished runs (and the grounding checkpoint) kept across sessions and clones, reused where "
        "their key is the same (default <out>/runs, none with --quick)"
    ),
]
KeepOption = Annotated[bool, typer.Option(help="restore from and keep in --store (--no-keep: neither)")]


@app.command()
def command(
    quick: Annotated[bool, typer.Option(help="tiny benchmark, few steps, one seed (CI)")] = False,
    out: Annotated[
        Path | None,
        typer.Option(help="report folder (default pipelines/results, or <work>/results with --quick)"),
    ] = None,
    work: Annotated[
        Path | None, typer.Option(help="data, workspace and runs (default workspace/reproduce[-quick])")
    ] = None,
    jobs: Annotated[int, typer.Option(help="runs at a time")] = max(1, min(4, os.cpu_count() or 1)),
    seeds: Annotated[
        int | None, typer.Option(help="number of seeds of every arm (default 3, quick 1)")
    ] = None,
    main_seeds: Annotated[
        int | None, typer.Option(help="number of seeds of curriculum, random and SFT (default 5, quick 1)")
    ] = None,
    steps: Annotated[int | None, typer.Option(help="optimizer steps per compared run")] = None,
    grounding_steps: Annotated[
        int | None, typer.Option(help="optimizer steps of the grounding stage")
    ] = None,
    base_model: Annotated[
        str | None,
        typer.Option(
            help="the starting model: a model folder or hub id instead of the embedded base (e.g. a real "
            "InternVL checkpoint on GPUs)"
        ),
    ] = None,
    budget: Annotated[
        str,
        typer.Option(
            help="the full edition's training budget: gate (the one `make gate` chose, read from --gate) "
            "or settings (Settings' own, e.g. with --steps)"
        ),
    ] = "gate",
    gate: Annotated[Path, typer.Option(help="the gate record the budget comes from")] = GATE_RECORD,
    methods: Annotated[
        str | None,
        typer.Option(
            help="only these compared runs, a comma list: main (curriculum, random, sft), sweeps, all, or "
            "method names (default: all)"
        ),
    ] = None,
    store: StoreOption = None,
    keep: KeepOption = True,
) -> int:
    try:
        picked = parse_methods(methods)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--methods") from None
    if budget not in ("gate", "settings"):
        raise typer.BadParameter(f"{budget!r}: gate or settings", param_hint="--budget")
    s, line = (QUICK if quick else FULL), None
    if not quick and budget == "gate":
        try:
            s, line = gate_settings(s if base_model is None else replace(s, base_model=base_model), gate)
        except ValueError as e:
            Console(stderr=True).print(f"[red]{e}", highlight=False)
            return 2
        Console(stderr=True).print(line, highlight=False)
    if seeds is not None:
        s = replace(s, seeds=tuple(range(seeds)), main_seeds=tuple(range(max(seeds, len(s.main_seeds)))))
    if main_seeds is not None:
        s = replace(s, main_seeds=tuple(range(main_seeds)))
    if steps is not None:
        s = replace(s, steps=steps)
    if grounding_steps is not None:
        s = replace(s, grounding_steps=grounding_steps)
    if base_model is not None:
        s = replace(s, base_model=base_model)
    work = work or Path("workspace") / ("reproduce-quick" if s.quick else "reproduce")
    out = out or (work / "results" if s.quick else Path("pipelines") / "results")
    kept = carry.store_folder(store, keep, s.quick, out)
    return reproduce(s, work, out, jobs, Console(stderr=True), picked, line, kept)


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    sys.exit(main())
