"""`curate report --train-run R`: what a training run's online difficulty changed, from the tables
`train run` folds into the workspace (train_rollouts, train_difficulty, train_events, train_runs).

Writes ``workspace/reports/train/<R>/``: ``correlation.png`` (Spearman rank correlation of the online
S_diff against the offline prior, over the run's steps), ``summary.json`` (that curve, promotions
and demotions per tier, deferrals and the answers they saved, the quarantine list), ``moved.html``
(the samples whose difficulty moved most: their offline answers beside their latest training
answers) and ``index.html``. Everything is read with SQL; nothing imports the trainer.
"""

from __future__ import annotations

import html
import io
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import polars as pl

from core.errors import CurateError
from core.workspace import Workspace, write_file_atomic
from curate.cards import Answer, Card, card_image
from curate.tier import spearman

POINTS = 40  # correlation points over the run at most
MOVED = 12  # samples on the moved-most page


class TrainReportError(CurateError):
    """No such training run, or a workspace without the training tables: one line."""


@dataclass
class TrainReport:
    run_id: str
    curriculum: str
    steps: int
    correlation: list[tuple[int, float | None]]
    transitions: list[dict[str, Any]]
    deferrals: int
    retries: int
    rollouts_saved: float
    rollouts_recorded: int
    quarantine: list[dict[str, Any]]
    moved: list[dict[str, Any]]
    files: list[Path] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k not in ("files", "moved")}
        d["moved"] = [
            {k: v for k, v in m.items() if k not in ("offline_answers", "train_answers")} for m in self.moved
        ]
        return d


def _rows(con, sql: str, params=()) -> list[dict[str, Any]]:
    rel = con.execute(sql, list(params))
    cols = [c[0] for c in rel.description]
    return [dict(zip(cols, r, strict=True)) for r in rel.fetchall()]


def correlation_over_steps(history: pl.DataFrame, points: int = POINTS) -> list[tuple[int, float | None]]:
    """(step, Spearman of online against offline S_diff over every sample's state as of that step)."""
    steps = sorted(history["step"].unique().to_list())
    if len(steps) > points:
        steps = [steps[round(i * (len(steps) - 1) / (points - 1))] for i in range(points)]
    out = []
    for t in steps:
        now = history.filter(pl.col("step") <= t).sort("step").group_by("sample_id").last()
        out.append((int(t), spearman(now["online_s_diff"].to_numpy(), now["offline_s_diff"].to_numpy())))
    return out


def manifest_rows(config: str, sample_ids: list[str]) -> dict[str, dict[str, Any]]:
    """The run's own manifest rows of ``sample_ids`` (image, size, prompt, boxes), from the stage
    files its resolved config names: what a card needs when the workspace does not hold the samples
    (manifests built elsewhere). Unreadable files are skipped: the card then says so."""
    try:
        cfg = tomllib.loads(config or "")
    except tomllib.TOMLDecodeError:
        return {}
    cfg = cfg.get("grpo", cfg)
    files = [Path(m) for m in cfg.get("manifests") or []]
    if cfg.get("plan"):
        plan = Path(cfg["plan"])
        try:
            files += [plan.parent / st["file"] for st in json.loads(plan.read_text()).get("stages", [])]
        except (OSError, ValueError, KeyError, TypeError):
            pass
    out: dict[str, dict[str, Any]] = {}
    want = set(sample_ids)
    for f in files:
        try:
            rows = pl.read_parquet(f).filter(pl.col("sample_id").is_in(list(want - set(out))))
        except (OSError, pl.exceptions.PolarsError):
            continue
        for r in rows.iter_rows(named=True):
            out.setdefault(r["sample_id"], {**r, "gt_boxes": r.get("boxes")})
    return out


def load(ws: Workspace, run_id: str, moved: int = MOVED) -> TrainReport:
    try:
        with ws.connect(read_only=True) as con:
            runs = _rows(con, "SELECT * FROM train_runs WHERE run_id = ?", [run_id])
            if not runs:
                known = [
                    r[0] for r in con.execute("SELECT run_id FROM train_runs ORDER BY run_id").fetchall()
                ]
                raise TrainReportError(
                    f"--train-run {run_id}: no training run of that id in {ws.db_path} "
                    f"(recorded: {', '.join(known) or 'none'})"
                )
            run = runs[0]
            history = pl.from_arrow(
                con.sql(
                    "SELECT step, sample_id, offline_s_diff, online_s_diff FROM train_difficulty WHERE run_id = $run",
                    params={"run": run_id},
                ).to_arrow_table()
            )
            transitions = _rows(
                con,
                """SELECT from_tier, to_tier, event, count(*) AS samples FROM train_events
                   WHERE run_id = ? AND event IN ('promote', 'demote') GROUP BY ALL ORDER BY ALL""",
                [run_id],
            )
            (deferrals, retries) = con.execute(
                "SELECT count(*) FILTER (event = 'defer'), count(*) FILTER (event = 'retry') FROM train_events WHERE run_id = ?",
                [run_id],
            ).fetchone()
            (saved,) = con.execute(
                "SELECT coalesce(sum(rollouts_saved), 0) FROM online_difficulty WHERE run_id = ?", [run_id]
            ).fetchone()
            (recorded,) = con.execute(
                "SELECT count(*) FROM train_rollouts WHERE run_id = ?", [run_id]
            ).fetchone()
            quarantine = _rows(
                con,
                """SELECT sample_id, dataset, offline_tier, round(online_s_diff, 4) AS online_s_diff, reason, last_step
                   FROM online_difficulty WHERE run_id = ? AND status = 'quarantined' ORDER BY sample_id""",
                [run_id],
            )
            top = _rows(
                con,
                """SELECT o.*, s.task, s.prompt_text, s.category, s.boxes AS gt_boxes, s.split, s.condition,
                          i.width, i.height, i.image_root || '/' || i.file_name AS image_path
                   FROM online_difficulty o LEFT JOIN samples s USING (sample_id)
                   LEFT JOIN images i ON i.image_id = s.image_id
                   WHERE o.run_id = ? AND o.n_updates > 0
                   ORDER BY abs(o.online_s_diff - o.offline_s_diff) DESC, o.sample_id LIMIT ?""",
                [run_id, moved],
            )
            missing = [m["sample_id"] for m in top if m.get("image_path") is None]
            found = manifest_rows(run["config"], missing) if missing else {}
            for m in top:
                for k, v in found.get(m["sample_id"], {}).items():
                    if m.get(k) is None and k in (
                        "task",
                        "prompt_text",
                        "category",
                        "gt_boxes",
                        "split",
                        "width",
                        "height",
                        "image_path",
                    ):
                        m[k] = v
                m["train_answers"] = _rows(
                    con,
                    """SELECT k, text, parsed_ok, boxes, iou FROM train_rollouts
                       WHERE run_id = ? AND sample_id = ? AND step = ? ORDER BY k""",
                    [run_id, m["sample_id"], m["last_step"]],
                )
                m["offline_answers"] = _rows(
                    con,
                    """SELECT r.k, r.text, r.parsed_ok, r.boxes, r.iou, r.run_id FROM rollouts r
                       JOIN score_runs sr USING (run_id)
                       WHERE r.sample_id = ? AND sr.finished_at IS NOT NULL
                       QUALIFY dense_rank() OVER (ORDER BY sr.finished_at DESC, r.run_id DESC) = 1
                       ORDER BY r.k""",
                    [m["sample_id"]],
                )
    except duckdb.Error as e:
        raise TrainReportError(
            f"{ws.db_path}: {str(e).splitlines()[0]} (no training run folded here yet?)"
        ) from None
    return TrainReport(
        run_id=run_id,
        curriculum=run["curriculum"],
        steps=int(run["steps_recorded"]),
        correlation=correlation_over_steps(history) if history.height else [],
        transitions=transitions,
        deferrals=int(deferrals),
        retries=int(retries),
        rollouts_saved=float(saved),
        rollouts_recorded=int(recorded),
        quarantine=quarantine,
        moved=top,
    )


# ----------------------------------------------------------------------------------------------
# files
def correlation_png(r: TrainReport) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=110)
    pts = [(t, c) for t, c in r.correlation if c is not None]
    if pts:
        ax.plot([t for t, _ in pts], [c for _, c in pts], marker="o", ms=3)
    ax.set_ylim(-1.05, 1.05)
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_xlabel("step")
    ax.set_ylabel("Spearman(online, offline S_diff)")
    ax.set_title(f"run {r.run_id} ({r.curriculum} curriculum): how far the online difficulty left the prior")
    ax.title.set_fontsize(9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _card(m: dict[str, Any], answers: list[dict[str, Any]]) -> Card:
    return Card(
        sample_id=m["sample_id"],
        dataset=m["dataset"],
        split=m.get("split") or "",
        task=m.get("task") or "",
        prompt_text=m.get("prompt_text") or "",
        category=m.get("category"),
        condition=m.get("condition") or "",
        image_path=m.get("image_path"),
        width=int(m.get("width") or 640),
        height=int(m.get("height") or 360),
        gt_boxes=[list(b) for b in (m.get("gt_boxes") or [])],
        answers=[
            Answer(
                int(a["k"]),
                a["text"],
                bool(a["parsed_ok"]),
                [list(b) for b in a["boxes"] or []],
                float(a["iou"]),
            )
            for a in answers
        ],
    )


def _jpeg(card: Card, width: int = 360) -> bytes:
    buf = io.BytesIO()
    card_image(card, width, labels=False).save(buf, format="JPEG", quality=88)
    return buf.getvalue()


def _e(v) -> str:
    return html.escape(str(v), quote=True)


def moved_html(r: TrainReport, images: dict[str, tuple[str, str]]) -> str:
    blocks = []
    for m in r.moved:
        off, tr = images[m["sample_id"]]
        mean_off = np.mean([a["iou"] for a in m["offline_answers"]]) if m["offline_answers"] else None
        mean_tr = np.mean([a["iou"] for a in m["train_answers"]]) if m["train_answers"] else None
        blocks.append(
            f"""<section><h3>{_e(m["sample_id"])} · {_e(m["dataset"])} · {_e(m.get("prompt_text") or "")}</h3>
<p>S_diff {m["offline_s_diff"]:.3f} offline ({_e(m["offline_tier"])}) &rarr; {m["online_s_diff"]:.3f} online
({_e(m["tier"])}, {m["n_updates"]} updates, last step {m["last_step"]}, {_e(m["status"])})</p>
<figure><img src="{_e(off)}" width="360"><figcaption>offline answers ({len(m["offline_answers"])}, mean IoU
{"-" if mean_off is None else f"{mean_off:.3f}"})</figcaption></figure>
<figure><img src="{_e(tr)}" width="360"><figcaption>answers at step {m["last_step"]} ({len(m["train_answers"])},
mean IoU {"-" if mean_tr is None else f"{mean_tr:.3f}"})</figcaption></figure></section>"""
        )
    body = "\n".join(blocks) or "<p>No sample was trained on yet.</p>"
    return f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>run {_e(r.run_id)}: samples whose difficulty moved most</title>
<style>body{{font-family:sans-serif;margin:1.5em}} figure{{display:inline-block;margin:0 1em 1em 0}}
section{{border-top:1px solid #ccc;padding-top:.5em}}</style></head><body>
<p><a href="index.html">run report</a></p>
<h1>Run {_e(r.run_id)}: the {len(r.moved)} samples whose difficulty moved most</h1>
<p>Ranked by |online - offline S_diff|. Left: the offline score run's answers; right: the latest training
group's. Ground truth solid green, answers dashed.</p>
{body}</body></html>
"""


def index_html(r: TrainReport) -> str:
    trans = (
        "".join(
            f"<tr><td>{_e(t['event'])}</td><td>{_e(t['from_tier'])}</td><td>{_e(t['to_tier'])}</td><td>{t['samples']}</td></tr>"
            for t in r.transitions
        )
        or "<tr><td colspan=4>none</td></tr>"
    )
    quar = (
        "".join(
            f"<tr><td>{_e(q['sample_id'])}</td><td>{_e(q['dataset'])}</td><td>{_e(q['reason'])}</td><td>{q['last_step']}</td></tr>"
            for q in r.quarantine
        )
        or "<tr><td colspan=4>none</td></tr>"
    )
    last = next((c for _, c in reversed(r.correlation) if c is not None), None)
    share = r.rollouts_saved / (r.rollouts_recorded + r.rollouts_saved) if r.rollouts_recorded else 0.0
    return f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>run {_e(r.run_id)}: online difficulty</title>
<style>body{{font-family:sans-serif;margin:1.5em}} td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}</style></head><body>
<h1>Training run {_e(r.run_id)} ({_e(r.curriculum)} curriculum, {r.steps} steps recorded)</h1>
<p>Rank correlation of online against offline S_diff at the last step: {"-" if last is None else f"{last:.3f}"}.</p>
<img src="correlation.png" alt="correlation over steps">
<h2>Promotions (to a harder tier) and demotions</h2><table><tr><th>event</th><th>from</th><th>to</th><th>samples</th></tr>{trans}</table>
<h2>Deferral</h2><p>{r.deferrals} deferrals, {r.retries} retries; {r.rollouts_saved:.0f} answers saved
(expected draws of deferred samples &times; G), {100 * share:.1f}% of the {r.rollouts_recorded} answers trained on.</p>
<h2>Quarantine (answers agree with each other, not with the label)</h2>
<table><tr><th>sample</th><th>dataset</th><th>reason</th><th>step</th></tr>{quar}</table>
<p><a href="moved.html">The samples whose difficulty moved most</a> (offline answers beside the latest training answers).</p>
</body></html>
"""


def write(ws: Workspace, r: TrainReport) -> Path:
    out = ws.root / "reports" / "train" / r.run_id
    images: dict[str, tuple[str, str]] = {}
    for m in r.moved:
        name = re.sub(r"[^A-Za-z0-9._-]", "_", m["sample_id"])
        for kind, answers in (("offline", m["offline_answers"]), ("train", m["train_answers"])):
            write_file_atomic(out / f"{name}-{kind}.jpg", _jpeg(_card(m, answers)))
        images[m["sample_id"]] = (f"{name}-offline.jpg", f"{name}-train.jpg")
    files = {
        "correlation.png": correlation_png(r),
        "summary.json": json.dumps(r.summary(), indent=2, default=str).encode(),
        "moved.html": moved_html(r, images).encode(),
        "index.html": index_html(r).encode(),  # last: a folder with index.html is a finished report
    }
    for name, data in files.items():
        write_file_atomic(out / name, data)
        r.files.append(out / name)
    drawn = {f for pair in images.values() for f in pair}
    for old in out.glob("*.jpg"):  # cards of samples that no longer make the page
        if old.name not in drawn:
            old.unlink(missing_ok=True)
    return out


def run_train_report(ws: Workspace, run_id: str) -> tuple[TrainReport, Path]:
    r = load(ws, run_id)
    return r, write(ws, r)
