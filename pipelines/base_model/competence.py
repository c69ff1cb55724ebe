"""How well a starting model sees: greedy competence on the reproduction benchmark's test splits,
per latent-difficulty tertile, G-answer coverage on its train splits, and an unseen sample world.

    python -m pipelines.base_model.competence [--model base] [--work build/competence] [--out DIR]
                                   [--train-limit 600] [--world-seed 5] [--quick]

Writes ``competence.json`` and ``competence.md`` (and, when the model has a ``build.json`` with a
held-out curve, ``curve.png``) into ``--out`` (default: the model folder for ``base``). The numbers
are the ones issue targets are stated in:

- per test split (RefCOCO family val / testA / testB / test, CODA test, BDD100K test): Acc@0.5,
  mean IoU, format rate, greedy decoding;
- per latent tertile (``pipelines.reproduce.data.sample_truth``) of the test splits: Acc@0.5 and mIoU,
  for the RefCOCO family and for driving (CODA + BDD100K) apart;
- on the train splits, G = 8 answers at temperature 1: the share of samples with at least one
  answer at IoU >= 0.5 and the share with all answers below IoU 0.1 (what the difficulty score
  needs: a spread of answers);
- the same greedy figures on a sample world (``curate sample --seed S``) the model never saw.
"""

from __future__ import annotations

import io
import json
import random
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import polars as pl
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from core.cli_options import job_main
from core.models.backend import EMBEDDED_HOW, embedded_folder, load_backend
from core.models.budget import batch_budget
from core.models.protocol import GenConfig
from core.samples import requests_for
from core.workspace import Workspace, write_file_atomic
from pipelines.curation import convert_entries
from pipelines.reproduce import data as repro_data
from pipelines.synth import entries as sample_entries
from pipelines.synth import write_all
from train.data import samples_of
from train.evaluate import evaluate, score_sample

REFER = ("refcoco", "refcoco+", "refcocog")
DRIVING = ("coda", "bdd100k")
TEST_SPLITS = {
    "refcoco": ("val", "testA", "testB"),
    "refcoco+": ("val", "testA", "testB"),
    "refcocog": ("val", "test"),
    "coda": ("test",),
    "bdd100k": ("test",),
}


def _examples(ws: Workspace, dataset: str, split: str, limit: int = 0) -> list:
    """The samples of one split; ``limit`` > 0 keeps a fixed random draw of that many."""
    ex = samples_of(ws, [(dataset, split)])
    if limit and len(ex) > limit:
        ex = random.Random(0).sample(ex, limit)
    return ex


def _summary(samples) -> dict[str, float | int | None]:
    if not samples:
        return {"n": 0, "acc50": None, "miou": None, "format_rate": None}
    iou = np.array([s.iou for s in samples])
    return {
        "n": len(samples),
        "acc50": float(np.mean(iou >= 0.5)),
        "miou": float(np.mean(iou)),
        "format_rate": float(np.mean([s.ok for s in samples])),
    }


def _greedy(backend, examples: list, progress, label: str, max_new_tokens: int | None) -> list:
    task = progress.add_task(label, total=len(examples))
    r = evaluate(
        backend, examples, batch_size=32, max_new_tokens=max_new_tokens,
        progress=lambda done, total: progress.update(task, completed=done),
    )  # fmt: skip
    return r.samples


def coverage(
    backend, examples: list, g: int, max_new_tokens: int | None, seed: int, progress, temperature: float = 1.0
) -> dict[str, Any]:
    """G answers per sample at ``temperature``: shares with any IoU >= 0.5 and all IoU < 0.1,
    over every sample and per family (``by_family``: refer, driving). ``max_new_tokens`` None:
    each batch's answer budget (core/models/budget.py), as scoring does."""
    task = progress.add_task(f"G={g} on train", total=len(examples))
    best, worst_all = [], []
    for i in range(0, len(examples), 16):
        batch = examples[i : i + 16]
        requests = requests_for(batch)
        gen = GenConfig(
            max_new_tokens=batch_budget(backend, requests, max_new_tokens),
            temperature=temperature,
            top_p=1.0,
            seed=seed,
        )
        for e, group in zip(batch, backend.sample(requests, g, gen), strict=True):
            ious = [score_sample(e, c, backend.adapter).iou for c in group]
            best.append(max(ious) >= 0.5)
            worst_all.append(max(ious) < 0.1)
        progress.update(task, completed=min(len(examples), i + 16))

    def shares(keep: list[bool]) -> dict[str, Any]:
        b = [v for v, k in zip(best, keep, strict=True) if k]
        w = [v for v, k in zip(worst_all, keep, strict=True) if k]
        return {
            "n": len(b),
            "g": g,
            "temperature": temperature,
            "share_any_iou_ge_0_5": float(np.mean(b)) if b else None,
            "share_all_iou_lt_0_1": float(np.mean(w)) if w else None,
        }

    fams = [("driving" if e.dataset in DRIVING else "refer") for e in examples]
    out = shares([True] * len(examples))
    out["by_family"] = {f: shares([x == f for x in fams]) for f in ("refer", "driving")}
    return out


# What the RefCOCO-pretrained ``base-refer`` never saw (repro_data.write_refer_corpus), as
# predicates over a test sample and its latent truth: each row of the held-out table compares the
# samples that have the factor with those that do not, within a family.
HELD_OUT = {
    name: (lambda e, t, has=has: has(e.category or "", t.get("fog") or 0.0))
    for name, has in repro_data.HELD_OUT.items()
}


def held_out_table(results: dict[str, list], examples: dict[str, Any], truth: dict[str, dict]) -> dict:
    """{family: {factor: {"unseen": summary, "seen": summary}}} over the test results, plus the
    road-camera frame itself (driving against refer) as ``frame``."""
    rows = [(k.split("/")[0], r) for k, v in results.items() for r in v]
    out: dict[str, Any] = {}
    for fam, datasets in (("refer", REFER), ("driving", DRIVING)):
        mine = [r for d, r in rows if d in datasets]
        out[fam] = {}
        for name, has in HELD_OUT.items():
            flag = [has(examples[r.sample_id], truth.get(r.sample_id, {})) for r in mine]
            out[fam][name] = {
                "unseen": _summary([r for r, f in zip(mine, flag, strict=True) if f]),
                "seen": _summary([r for r, f in zip(mine, flag, strict=True) if not f]),
            }
    out["frame"] = {
        "unseen": _summary([r for d, r in rows if d in DRIVING]),
        "seen": _summary([r for d, r in rows if d in REFER]),
    }
    return out


def run(
    model: str,
    work: Path,
    train_limit: int,
    world_seed: int,
    quick: bool,
    console: Console,
    per_split: int = 0,
    temperature: float = 1.0,
) -> dict:
    """The report's numbers; ``per_split`` > 0 evaluates a fixed draw of that many samples per split."""
    backend = load_backend(model, batch_size=32)
    max_new = None  # the answer budget of each batch, as curate score and train eval
    work.mkdir(parents=True, exist_ok=True)
    sizes = repro_data.QUICK if quick else repro_data.FULL
    ws = Workspace(work / ("bench-quick" if quick else "bench") / "ws")
    data = ws.root.parent / "data"
    entries = repro_data.write_benchmark(data, 1, sizes=dict(sizes))
    if not ws.db_path.exists():
        list(convert_entries(ws, entries))
    truth_df = repro_data.sample_truth(ws, data / "latent.parquet").select("sample_id", "bucket", "fog")
    truth = {r["sample_id"]: r for r in truth_df.iter_rows(named=True)}
    bucket = {k: r["bucket"] for k, r in truth.items()}
    seen_examples: dict[str, Any] = {}
    out: dict[str, Any] = {
        "model": model,
        "fingerprint": backend.fingerprint,
        "quick": quick,
        "per_split": per_split,
    }
    cols = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}")]
    with Progress(*cols, TimeRemainingColumn(), console=console) as progress:
        results: dict[str, list] = {}
        for d, splits in TEST_SPLITS.items():
            for s in splits:
                ex = _examples(ws, d, s, per_split)
                seen_examples.update((e.sample_id, e) for e in ex)
                if ex:
                    results[f"{d}/{s}"] = _greedy(backend, ex, progress, f"{d}/{s}", max_new)
        out["test"] = {k: _summary(v) for k, v in results.items()}
        fam = {"refer": REFER, "driving": DRIVING}

        def pick(datasets, tertile=None) -> list:
            return [
                r
                for k, v in results.items()
                if k.split("/")[0] in datasets
                for r in v
                if tertile is None or bucket.get(r.sample_id) == tertile
            ]

        out["family"] = {f: _summary(pick(ds)) for f, ds in fam.items()}
        out["refer_val"] = _summary([r for d in REFER for r in results.get(f"{d}/val", [])])
        out["tertile"] = {f: {b: _summary(pick(ds, b)) for b in repro_data.BUCKETS} for f, ds in fam.items()}
        out["held_out"] = held_out_table(results, seen_examples, truth)
        train = [e for d in (*REFER, *DRIVING) for e in _examples(ws, d, "train")]
        random.Random(0).shuffle(train)
        out["train_g8"] = coverage(backend, train[:train_limit], 8, max_new, 0, progress, temperature)
        # a world the model never saw: the sample data of another seed, every split
        wdir = work / f"world-{world_seed}"
        wws = Workspace(wdir / "ws")
        write_all(wdir / "data", world_seed)
        if not wws.db_path.exists():
            list(convert_entries(wws, sample_entries(wdir / "data")))
        unseen: dict[str, list] = {}
        for d in (*REFER, *DRIVING, "cctsdb"):
            for s in ("train", "val", "test", "testA", "testB"):
                ex = _examples(wws, d, s, per_split)
                if ex:
                    unseen[f"{d}/{s}"] = _greedy(backend, ex, progress, f"seed {world_seed} {d}/{s}", max_new)
        out["unseen_world"] = {
            "seed": world_seed,
            "splits": {k: _summary(v) for k, v in unseen.items()},
            "refer": _summary([r for k, v in unseen.items() if k.split("/")[0] in REFER for r in v]),
            "driving": _summary([r for k, v in unseen.items() if k.split("/")[0] in DRIVING for r in v]),
        }
    return out


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def markdown(res: dict) -> str:
    lines = [
        f"Competence of `{res['model']}` ({res['fingerprint'][:12]}), greedy decoding, benchmark seed 1"
        + (" (quick sizes)" if res["quick"] else "")
        + (f", at most {res['per_split']} samples per split (a fixed draw)" if res.get("per_split") else ""),
        "",
        "| split | n | Acc@0.5 | mIoU | format |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    rows = list(res["test"].items()) + [("RefCOCO family val", res["refer_val"])]
    rows += [(f"all {k}", v) for k, v in res["family"].items()]
    for k, m in rows:
        lines.append(
            f"| {k} | {m['n']} | {_pct(m['acc50'])} | {_pct(m['miou'])} | {_pct(m['format_rate'])} |"
        )
    lines += [
        "",
        "| latent tertile | refer Acc@0.5 | refer mIoU | driving Acc@0.5 | driving mIoU |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for b in repro_data.BUCKETS:
        r, d = res["tertile"]["refer"][b], res["tertile"]["driving"][b]
        lines.append(
            f"| {b} | {_pct(r['acc50'])} | {_pct(r['miou'])} | {_pct(d['acc50'])} | {_pct(d['miou'])} |"
        )
    if res.get("held_out"):
        lines += [
            "",
            "| held-out factor | family | unseen n | unseen Acc@0.5 | unseen mIoU | seen n | seen Acc@0.5 | seen mIoU |",
        ]
        lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
        ho = res["held_out"]
        cells = [(f, fam, ho[fam][f]) for fam in ("refer", "driving") for f in ho[fam]]
        cells.append(("road-camera frame (driving vs refer)", "all", ho["frame"]))
        for f, fam, m in cells:
            u, s_ = m["unseen"], m["seen"]
            lines.append(
                f"| {f} | {fam} | {u['n']} | {_pct(u['acc50'])} | {_pct(u['miou'])} | {s_['n']} | "
                f"{_pct(s_['acc50'])} | {_pct(s_['miou'])} |"
            )
    g = res["train_g8"]
    t = g.get("temperature", 1.0)
    lines += [
        "",
        f"Train splits, G = {g['g']} at temperature {t:g}, {g['n']} samples: "
        f"{_pct(g['share_any_iou_ge_0_5'])}% with an answer at IoU >= 0.5, "
        f"{_pct(g['share_all_iou_lt_0_1'])}% with all answers below IoU 0.1"
        + "".join(
            f"; {f} ({m['n']}): {_pct(m['share_any_iou_ge_0_5'])}% / {_pct(m['share_all_iou_lt_0_1'])}%"
            for f, m in (g.get("by_family") or {}).items()
        )
        + ".",
        "",
    ]
    u = res["unseen_world"]
    lines.append(
        f"Unseen sample world (seed {u['seed']}): refer Acc@0.5 {_pct(u['refer']['acc50'])}, mIoU "
        f"{_pct(u['refer']['miou'])}; driving Acc@0.5 {_pct(u['driving']['acc50'])}, mIoU "
        f"{_pct(u['driving']['miou'])}, format {_pct(u['driving']['format_rate'])}."
    )
    return "\n".join(lines) + "\n"


def probe_series(record: dict) -> list[tuple[str, list[dict], bool]]:
    """What the probe panel draws: (label, teacher-forced points, is the build) per line, each
    recipe probe's, then the build's own.

    A probe whose points are all points of the build's own curve (the build recorded as a probe
    of an earlier segment) is drawn once, as the build.
    """
    own = [p for p in record.get("curve") or [] if p.get("heldout_coord_err") is not None]
    seen = {(p["step"], p["heldout_coord_err"]) for p in own}
    series = []
    for name, points in (record.get("levers") or {}).items():
        pts = [p for p in points if p.get("heldout_coord_err") is not None]
        if pts and not all((p["step"], p["heldout_coord_err"]) in seen for p in pts):
            series.append((name, pts, False))
    if series and own:
        kept = (record.get("best") or {}).get("step", record.get("step", own[-1]["step"]))
        series.append((f"this build, {own[-1]['step']:,} steps (kept: step {kept:,})", own, True))
    return series


def plot_curve(build_json: Path, png: Path) -> Path | None:
    """The build's held-out curve (train vs held-out IoU per step) as a PNG; None without one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    record = json.loads(build_json.read_text())
    curve = record.get("curve") or []
    if not curve:
        return None
    df = pl.DataFrame(curve)
    probes = probe_series(record)  # recipe probes (and the build) as teacher-forced points
    fig, axes = plt.subplots(1, 3 if probes else 2, figsize=(15 if probes else 10, 3.6))
    ax, bx = axes[0], axes[1]
    for col, style in (
        ("heldout_rec_miou", "C0-"), ("train_rec_miou", "C0--"),
        ("heldout_ground_miou", "C1-"), ("train_ground_miou", "C1--"),
    ):  # fmt: skip
        if col in df.columns:
            ax.plot(df["step"], df[col], style, label=col.replace("_miou", ""))
    ax.set_xlabel("step")
    ax.set_ylabel("mean IoU (greedy)")
    ax.set_title("held-out (solid) vs train world (dashed)")
    ax.legend(fontsize=7)
    bx.plot(df["step"], df["loss_ema"], "k-")
    bx.set_xlabel("step")
    bx.set_ylabel("training loss, every part (EMA)")
    bx.set_yscale("log")
    if probes:
        cx = axes[2]
        for i, (name, pts, is_build) in enumerate(probes):
            color = "k" if is_build else f"C{i}"
            cx.plot([p["step"] for p in pts], [p["heldout_coord_err"] for p in pts], f"{color}o-", label=name)
            blind = [p for p in pts if p.get("heldout_coord_err_shuffled") is not None]
            cx.plot([p["step"] for p in blind], [p["heldout_coord_err_shuffled"] for p in blind], f"{color}:")
        cx.set_xlabel("step")
        cx.set_ylabel("coordinate error, 0-1000 (teacher-forced)")
        cx.set_title("probes: own image (solid), shuffled (dotted)")
        cx.legend(fontsize=6)
    fig.tight_layout()
    data = io.BytesIO()
    fig.savefig(data, format="png", dpi=110)
    plt.close(fig)
    return write_file_atomic(png, data.getvalue())


app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])


@app.command()
def command(
    model: Annotated[str, typer.Option(help="an embedded model name or a model folder")] = "base",
    work: Annotated[Path, typer.Option(help="where the generated worlds lie")] = Path("build") / "competence",
    out: Annotated[Path | None, typer.Option(help="default the embedded model's folder, else --work")] = None,
    train_limit: Annotated[int, typer.Option(help="driving train samples in the G = 8 coverage")] = 600,
    world_seed: Annotated[int, typer.Option(help="the unseen world's generator seed")] = 5,
    quick: Annotated[bool, typer.Option(help="small worlds (tests)")] = False,
    temperature: Annotated[float, typer.Option(help="the G = 8 coverage's sampling temperature")] = 1.0,
    per_split: Annotated[int, typer.Option(help="evaluate a fixed draw of N samples per split (0: all)")] = 0,
) -> int:
    console = Console()
    res = run(model, work, train_limit, world_seed, quick, console, per_split, temperature)
    embedded = model in EMBEDDED_HOW
    folder = embedded_folder(model) if embedded else Path(model)  # where a build.json may lie
    out = out or (folder if embedded else work)
    out.mkdir(parents=True, exist_ok=True)
    write_file_atomic(out / "competence.json", json.dumps(res, indent=1) + "\n")
    write_file_atomic(out / "competence.md", markdown(res))
    if (folder / "build.json").is_file():
        plot_curve(folder / "build.json", out / "curve.png")
    console.print(markdown(res))
    return 0


def main(argv: list[str] | None = None) -> int:
    return job_main(app, argv)


if __name__ == "__main__":
    raise SystemExit(main())
