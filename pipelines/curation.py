"""`make curate`: the whole curation pipeline on the embedded sample data.

generate the synthetic datasets -> convert every dataset (each format's own files) -> score
(G = 8) -> tier (by model and by heuristic) -> manifest (the paper's curriculum) -> report.

The model is the embedded base one when it is built (``core/models/base/config.json``), else the
embedded tiny one, else the deterministic fake backend; the output says which. Both embedded
models are real transformers models on the CPU: they score ``SCORE_SUBSET``, the first rows by
sample id of each dataset the manifests use, one score run per dataset, to keep `make curate`
within its 3-minute budget. Tiers, manifests and the report then read those runs together;
`curate score` scores the rest.
The fake backend scores every sample in one run, in seconds.

Re-running is quick and changes nothing: generation is skipped when its marker matches,
conversions replace their rows with the same rows, the score run is found finished, and tiers,
manifests and reports are rewritten only when their content would change.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

from rich.console import Console
from rich.table import Table

from core.difficulty import DifficultyWeights
from core.models.backend import embedded_folder, load_backend
from core.workspace import Workspace, now, write_file_atomic
from curate.convert import ConvertOptions, convert, write
from curate.manifest import ManifestConfig, run_manifest
from curate.report import run_report
from curate.score import ScoreConfig, ScoreError, run_score, skip_line
from curate.tier import TierConfig, run_tier
from pipelines import synth

CONVERT_SQL = (
    "SELECT dataset, task, count(*) AS n, round(avg(rel_size), 4) AS mean_rel_size FROM samples GROUP BY ALL ORDER BY ALL",
    "SELECT dataset, kind, reason, count(*) AS n FROM rejects GROUP BY ALL ORDER BY n DESC LIMIT 10",
)
EXAMPLE_SQL = (
    "SELECT dataset, tier, count(*) AS n, round(avg(s_diff), 3) AS mean_s_diff FROM difficulty WHERE kept GROUP BY ALL ORDER BY ALL",
    "SELECT sample_id, dataset, prompt_text, round(s_diff, 3) AS s_diff, tier FROM difficulty "
    "WHERE condition = 'night' AND category = 'pedestrian' ORDER BY s_diff DESC LIMIT 5",
)
STAGES = ("convert", "score", "tier", "manifest", "report")
# (dataset, split, samples) scored by an embedded model (see the module docstring)
SCORE_SUBSET = (
    ("coda", None, 320),
    ("bdd100k", "train", 200),
    ("refcoco", "train", 60),
    ("refcoco+", "train", 60),
    ("refcocog", "train", 60),
)


def convert_entries(ws: Workspace, entries: dict[str, dict], opts: ConvertOptions | None = None):
    """``curate convert`` of every ``{name: convert keyword arguments}`` entry into ``ws``; yields
    (name, ConvertResult) as each is written."""
    opts = opts or ConvertOptions()
    for name, entry in entries.items():
        entry = dict(entry)
        dataset = entry.pop("dataset")
        started = now()
        result = convert(
            dataset, options=opts, extra={"workspace_images": ws.root / "images" / dataset}, **entry
        )
        write(ws, result, opts, started)
        yield name, result


def convert_all(ws: Workspace, data: Path, console: Console) -> Table:
    table = Table(title="converted (records in = out + rejected)", title_justify="left")
    for c in ("entry", "kind", "in", "out", "rejected", "samples"):
        table.add_column(c, justify="left" if c in ("entry", "kind") else "right")
    for name, result in convert_entries(ws, synth.write_all(data)):
        for i, (kind, c) in enumerate(k for k in result.counts.items() if k[1]["in"]):
            table.add_row(
                name if i == 0 else "",
                kind,
                str(c["in"]),
                str(c["out"]),
                str(c["rejected"]),
                str(result.samples.num_rows) if i == 0 else "",
            )
    return table


def default_model() -> str:
    """The embedded base model, else the embedded tiny one, else the fake backend."""
    for name in ("base", "tiny"):
        if (embedded_folder(name) / "config.json").is_file():
            return name
    return "fake"


def run(
    ws: Workspace, data: Path | None, console: Console, *, through: str = "report", model: str | None = None
) -> None:
    """The pipeline up to and including stage ``through`` (one of ``STAGES``)."""
    if through not in STAGES:
        raise ValueError(f"through={through!r}: one of {', '.join(STAGES)}")
    upto = STAGES[: STAGES.index(through) + 1]
    data = Path(data) if data else ws.root / "sample_data"
    with console.status("generating sample data and converting every dataset ..."):
        table = convert_all(ws, data, console)
    console.print(table)
    runs: list[str] = []
    if "score" in upto:
        runs = score_stage(ws, console, model or default_model())
    if "tier" in upto:
        tier_stage(ws, console, runs)
    if "manifest" in upto:
        manifest_stage(ws, console, runs)
    if "report" in upto:
        report_stage(ws, console, runs)
    where = [
        ("sample data", data),
        ("tables", f"{ws.root / 'parquet'}/<dataset>/{{images,objects,samples,rejects}}.parquet"),
        ("database", ws.db_path),
    ]
    if "score" in upto:
        where.append(("score runs", ws.root / "scores"))
    if "manifest" in upto:
        where.append(("manifests", ws.root / "manifests"))
    if "report" in upto:
        where.append(("report", ws.root / "reports" / "index.html"))
    console.print()
    for label, path in where:
        console.print(f"{label:13s} {path}", highlight=False, soft_wrap=True)
    console.print("\ntry:")
    for q in EXAMPLE_SQL if "tier" in upto else CONVERT_SQL:
        console.print(f'  curate sql -w {ws.root} "{q}"', highlight=False, soft_wrap=True)


def score_configs(model: str) -> tuple[list[ScoreConfig], str]:
    """The pipeline's score runs for ``model`` and a line saying what scores them."""
    if model in ("base", "tiny"):
        n = sum(k for *_, k in SCORE_SUBSET)
        note = f"the embedded {model} model, on {n} samples ({', '.join(f'{d} {k}' for d, _, k in SCORE_SUBSET)})"
        return [
            ScoreConfig(model=model, n_samples=8, dataset=d, split=sp, limit=k) for d, sp, k in SCORE_SUBSET
        ], note
    note = model
    if model == "fake":
        note = "the deterministic fake backend (no embedded model is built: `make base-model`)"
    return [ScoreConfig(model=model, n_samples=8)], note


def score_processes() -> int:
    """Scorer processes: ``CURATE_SCORE_PROCS`` (torchrun, one thread each) when set,
    else one. One is the default because on this project's 2-vCPU machine two 1-thread processes
    scored the make curate runs at 0.79x the speed of one 2-thread process (bench/bench_curate_score.py:
    the two vCPUs give about 1.1x of one core, and each process loads the model and starts gloo)."""
    if os.environ.get("CURATE_SCORE_PROCS") and not os.environ.get("WORLD_SIZE"):
        return max(1, int(os.environ["CURATE_SCORE_PROCS"]))
    return 1


def score_stage(ws: Workspace, console: Console, model: str) -> list[str]:
    """Score runs for the pipeline; returns their ids."""
    configs, note = score_configs(model)
    n_procs = score_processes()
    procs = f", {n_procs} processes" if n_procs > 1 else ""
    console.print(f"scoring with {note}{procs}", highlight=False, soft_wrap=True)
    return score_all(ws, console, model, configs, n_procs)


def score_all(
    ws: Workspace, console: Console, model: str, configs: list[ScoreConfig], n_procs: int
) -> list[str]:
    """``configs``' score runs with ``model``, in this process or, with ``n_procs`` > 1, under
    torchrun (one thread each, every run's parts dealt out by rank); returns their ids. What `make
    curate` and the reproduction both score with."""
    if n_procs == 1:
        return score_runs(ws, console, model, configs)
    with tempfile.TemporaryDirectory() as tmp:
        spec, ids = Path(tmp) / "configs.json", Path(tmp) / "runs.json"
        spec.write_text(
            json.dumps({"workspace": str(ws.root), "model": model, "configs": [asdict(c) for c in configs]})
        )
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            str(n_procs),
        ]
        cmd += ["-m", "pipelines.curation", str(spec), str(ids)]
        done = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, check=False)
        if done.returncode != 0 or not ids.is_file():
            raise ScoreError(f"the scorer processes exited with {done.returncode}: {' '.join(cmd[1:])}")
        return json.loads(ids.read_text())


def score_runs(ws: Workspace, console: Console, model: str, configs: list[ScoreConfig]) -> list[str]:
    """``configs``' score runs in this process (one rank of several under torchrun); their ids."""
    runs = []
    with console.status(f"loading {model} ..."):
        backend = load_backend(model)
    for cfg in configs:
        with console.status(f"scoring {cfg.dataset or 'every dataset'} (G = 8) ..."):
            out = run_score(ws, cfg, backend=backend)
        runs.append(out.run_id)
        if out.already_finished:
            console.print(f"score run {out.run_id}: already finished", highlight=False)
        else:
            s = out.summary
            console.print(
                f"score run {out.run_id}: {out.n_scored} samples scored, {out.n_skipped} skipped; "
                f"format rate {s.get('format_rate', 0):.3f}, mean IoU {s.get('iou_mean', 0):.3f}",
                highlight=False,
            )
        for g in out.summary.get("skips", []):
            console.print(skip_line(g), highlight=False, soft_wrap=True)
    return runs


def _score_rank(spec: str, ids_file: str) -> int:
    """One scorer process of ``score_all`` under torchrun: rank 0 prints and writes the run ids."""
    job = json.loads(Path(spec).read_text())
    configs = [ScoreConfig(**{**c, "weights": DifficultyWeights(**c["weights"])}) for c in job["configs"]]
    rank = int(os.environ.get("RANK", "0"))
    runs = score_runs(Workspace(Path(job["workspace"])), Console(quiet=rank != 0), job["model"], configs)
    if rank == 0:
        write_file_atomic(Path(ids_file), json.dumps(runs))
    return 0


def tier_stage(ws: Workspace, console: Console, runs: list[str]) -> None:
    for run_id in runs or [None]:
        heur = run_tier(ws, TierConfig(by="heuristic"), run_id)
        out = run_tier(ws, TierConfig(by="model"), run_id)
        s = out.summary
        reasons = ", ".join(f"{r} {n}" for r, n in s["flagged_by_reason"].items()) or "none"
        rho = "n/a" if s["spearman"] is None else f"{s['spearman']:.3f}"
        console.print(
            f"tiers of {out.run_id} (by model and by heuristic): {s['n_kept']} kept, {s['n_flagged']} flagged "
            f"({reasons}); Spearman model vs heuristic {rho}"
            + ("" if out.changed or heur.changed else " (unchanged)"),
            highlight=False,
        )


def manifest_stage(ws: Workspace, console: Console, runs: list[str]) -> None:
    out = run_manifest(ws, ManifestConfig(run_ids=tuple(runs)))
    t = Table(title=f"manifests ({out.plan.schedule})", title_justify="left")
    for c in ("file", "steps", "rows", "easy", "medium", "hard"):
        t.add_column(c, justify="left" if c in ("file", "steps") else "right")
    for st in out.plan.stages:
        t.add_row(
            st.file,
            f"{st.steps[0]}-{st.steps[1]}",
            str(st.rows),
            *(str(st.rows_by_tier.get(k, 0)) for k in ("easy", "medium", "hard")),
        )
    console.print(t)
    for note in out.plan.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)


def report_stage(ws: Workspace, console: Console, runs: list[str]) -> None:
    with console.status("drawing the report ..."):
        out = run_report(ws, tuple(runs))
    console.print(f"report: {len(out.files)} files, {len(out.changed)} changed", highlight=False)


if __name__ == "__main__":  # one scorer process of ``score_stage`` (started by it under torchrun)
    raise SystemExit(_score_rank(*sys.argv[1:3]))
