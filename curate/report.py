"""`curate report`: the difficulty data as pictures, under ``workspace/reports/``.

    iou_scatter.png          mean IoU vs IoU variance of the G answers, coloured by tier (x: flagged)
    s_diff_by_dataset.png    S_diff histograms per dataset, stacked by tier
    s_diff_by_category.png   S_diff per category (the most frequent ones), as box plots
    s_diff_by_condition.png  S_diff per driving condition, as box plots
    heuristic_vs_model.png   heuristic h_diff vs model S_diff, and the tier confusion matrix
    stages.png               tier and dataset composition of each manifest stage (if manifests exist)
    index.html               one page showing all of them, with the tier counts and the source run
    gallery-*.html, card-*   the sample gallery: cards of chosen samples with their boxes drawn
                             (curate/gallery.py; at most gallery.CAP cards a page, picked in SQL)

A file whose bytes would not change is left alone, so a rerun touches nothing.
"""

from __future__ import annotations

import html
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from core.errors import CurateError
from core.plan import Plan
from core.views import Selection, select_runs
from core.workspace import Workspace, write_file_atomic
from curate import gallery
from curate.gallery import CAP, GalleryOutcome
from curate.tier import spearman

TIER_COLORS = {"easy": "#2a9d8f", "medium": "#e9c46a", "hard": "#e76f51"}
FLAGGED = "#8d99ae"
TIER_ORDER = ("easy", "medium", "hard")


class ReportError(CurateError):
    pass


ROWS_SQL = """
SELECT t.sample_id, t.run_id, s.dataset, s.split, s.task, coalesce(s.category, '(none)') AS category, s.condition,
       sc.iou_mean, sc.iou_var, sc.s_diff, t.h_diff, t.tier, t.kept, t.filter_reason, h.tier AS heuristic_tier
FROM tiers t
JOIN samples s USING (sample_id)
-- each (dataset, split) reads the tiers of the score run the run-selection rule gives it
JOIN score_selection x ON x.run_id = t.run_id AND x.dataset = s.dataset AND x.split = s.split
JOIN scores sc ON sc.run_id = t.run_id AND sc.sample_id = t.sample_id
LEFT JOIN tiers h ON h.run_id = t.run_id AND h.sample_id = t.sample_id AND h.scorer = 'heuristic'
WHERE t.scorer = 'model'
"""


@dataclass
class ReportData:
    selection: Selection
    rows: pl.DataFrame  # one row per tiered sample (ROWS_SQL)
    stages: pl.DataFrame | None  # manifest rows of every stage file, or None
    plan: Plan | None  # the manifests' plan.json, if written

    @property
    def run_ids(self) -> list[str]:
        return self.selection.run_ids


def load(ws: Workspace, run_ids: Sequence[str] = (), model: str | None = None) -> ReportData:
    """The tiered samples of the score runs the run-selection rule picks, and the manifests."""
    import duckdb

    with ws.connect(read_only=True) as con:
        try:
            sel = select_runs(con, run_ids, model)
            tiered = {
                r for (r,) in con.execute("SELECT run_id FROM tier_runs WHERE scorer = 'model'").fetchall()
            }
            sel.register(con)
            rows = pl.from_arrow(con.sql(ROWS_SQL).to_arrow_table()).sort("sample_id")
        except duckdb.CatalogException as e:
            raise ReportError(f"no tiers yet ({str(e).splitlines()[0]}): run `curate tier` first") from None
    untiered = [r for r in sel.run_ids if r not in tiered]
    if untiered:
        r = untiered[0]
        raise ReportError(f"score run {r} has no model tiers: run `curate tier --run-id {r}` first")
    mdir = ws.root / "manifests"
    plan = (
        Plan.read(mdir / "plan.json") if (mdir / "plan.json").exists() else None
    )  # checked, as train reads it
    stages = None
    if plan is not None:
        files = [mdir / s.file for s in plan.stages if (mdir / s.file).exists()]
        if files:
            stages = pl.concat(
                [pl.read_parquet(f, columns=["dataset", "tier", "stage", "weight"]) for f in files]
            )
    return ReportData(sel, rows, stages, plan)


# ----------------------------------------------------------------------------------------------
# figures: each takes the data and returns a matplotlib figure


def _runs(d: ReportData) -> str:
    return f"run {d.run_ids[0]}" if len(d.run_ids) == 1 else f"{len(d.run_ids)} runs"


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "figure.dpi": 110,
            "font.size": 9,
            "axes.titlesize": 10,
            "axes.spines.top": False,
            "axes.spines.right": False,
        }
    )
    return plt


def fig_iou_scatter(d: ReportData):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.8))
    r = d.rows
    rng = np.random.default_rng(0)  # a little jitter: many samples share IoU 0 / variance 0
    for t in TIER_ORDER:
        g = r.filter(pl.col("kept") & (pl.col("tier") == t))
        jx = rng.uniform(-0.004, 0.004, g.height)
        ax.scatter(
            g["iou_mean"] + jx,
            g["iou_var"],
            s=9,
            alpha=0.6,
            color=TIER_COLORS[t],
            label=f"{t} ({g.height})",
            linewidths=0,
        )
    f = r.filter(~pl.col("kept"))
    if f.height:
        ax.scatter(
            f["iou_mean"],
            f["iou_var"],
            s=16,
            marker="x",
            color=FLAGGED,
            linewidths=0.8,
            label=f"flagged ({f.height})",
        )
    ax.set_xlabel("mean IoU of the G answers")
    ax.set_ylabel("IoU variance of the G answers")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.005, max(0.26, float(r["iou_var"].max() or 0) + 0.01))
    ax.set_title(f"Agreement vs accuracy per sample, coloured by model tier ({_runs(d)})")
    ax.legend(loc="upper right", frameon=False, markerscale=2)
    fig.tight_layout()
    return fig


def fig_by_dataset(d: ReportData):
    plt = _plt()
    names = sorted(d.rows["dataset"].unique().to_list())
    ncol = min(4, len(names))
    nrow = -(-len(names) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.5 * nrow), squeeze=False, sharex=True)
    bins = np.linspace(0, 1, 26)
    for ax, name in zip(axes.flat, names, strict=False):
        g = d.rows.filter(pl.col("dataset") == name)
        stacks = [g.filter(pl.col("kept") & (pl.col("tier") == t))["s_diff"].to_numpy() for t in TIER_ORDER]
        stacks.append(g.filter(~pl.col("kept"))["s_diff"].to_numpy())
        ax.hist(
            stacks,
            bins=bins,
            stacked=True,
            color=[*TIER_COLORS.values(), FLAGGED],
            label=[*TIER_ORDER, "flagged"],
        )
        ax.set_title(f"{name} (n={g.height})")
    for ax in axes.flat[len(names) :]:
        ax.set_visible(False)
    for i, ax in enumerate(axes.flat[: len(names)]):
        ax.xaxis.set_tick_params(labelbottom=True)  # sharex hides them above the hidden panels
        if i + ncol >= len(names):
            ax.set_xlabel("S_diff (higher = harder)")
    for ax in axes[:, 0]:
        ax.set_ylabel("samples")
    axes.flat[0].legend(frameon=False, fontsize=7)
    fig.suptitle("S_diff per dataset, stacked by model tier")
    fig.tight_layout()
    return fig


def _boxes(d: ReportData, col: str, top: int, title: str):
    plt = _plt()
    counts = d.rows.group_by(col).len().sort(["len", col], descending=[True, False]).head(top)
    order = (
        d.rows.filter(pl.col(col).is_in(counts[col].to_list()))
        .group_by(col)
        .agg(pl.col("s_diff").median().alias("med"), pl.len().alias("n"), pl.col("s_diff"))
        .sort(["med", col])
    )
    fig, ax = plt.subplots(figsize=(7, 0.32 * order.height + 1.4))
    data = [np.asarray(v) for v in order["s_diff"].to_list()]
    bp = ax.boxplot(data, orientation="horizontal", patch_artist=True, widths=0.6, showfliers=False)
    for patch in bp["boxes"]:
        patch.set_facecolor("#a8dadc")
    ax.set_yticks(
        range(1, order.height + 1), [f"{c}  (n={n})" for c, n in zip(order[col], order["n"], strict=True)]
    )
    ax.set_xlabel("S_diff (higher = harder)")
    ax.set_xlim(0, 1)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def fig_by_category(d: ReportData):
    return _boxes(d, "category", 18, "S_diff per category (most frequent 18), easiest at the bottom")


def fig_by_condition(d: ReportData):
    return _boxes(d, "condition", 12, "S_diff per driving condition, easiest at the bottom")


def fig_heuristic(d: ReportData):
    plt = _plt()
    has_h = d.rows["heuristic_tier"].null_count() < d.rows.height
    fig, axes = plt.subplots(1, 2 if has_h else 1, figsize=(10 if has_h else 5.5, 4.2), squeeze=False)
    ax = axes[0, 0]
    for t in TIER_ORDER:
        g = d.rows.filter(pl.col("tier") == t)
        ax.scatter(g["h_diff"], g["s_diff"], s=7, alpha=0.5, color=TIER_COLORS[t], label=t, linewidths=0)
    rho = spearman(d.rows["s_diff"], d.rows["h_diff"])
    ax.set_xlabel("heuristic h_diff (size, occlusion, wording)")
    ax.set_ylabel("model S_diff")
    ax.set_title(
        f"Heuristic vs model difficulty (Spearman {rho:.2f})" if rho is not None else "Heuristic vs model"
    )
    ax.legend(frameon=False, title="model tier", fontsize=7)
    if has_h:
        ax = axes[0, 1]
        m = np.zeros((3, 3), int)
        for a, b, n in d.rows.group_by("tier", "heuristic_tier").len().iter_rows():
            if a in TIER_ORDER and b in TIER_ORDER:
                m[TIER_ORDER.index(a), TIER_ORDER.index(b)] = n
        ax.imshow(m, cmap="Blues")
        for i in range(3):
            for j in range(3):
                ax.text(
                    j,
                    i,
                    str(m[i, j]),
                    ha="center",
                    va="center",
                    color="white" if m[i, j] > m.max() / 2 else "black",
                )
        ax.set_xticks(range(3), TIER_ORDER)
        ax.set_yticks(range(3), TIER_ORDER)
        ax.set_xlabel("heuristic tier")
        ax.set_ylabel("model tier")
        ax.set_title(f"Tier agreement: {np.trace(m) / max(1, m.sum()):.0%} on the diagonal")
        ax.spines[:].set_visible(False)
    fig.tight_layout()
    return fig


def fig_stages(d: ReportData):
    plt = _plt()
    s = d.stages
    stages = sorted(s["stage"].unique().to_list())
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    labels = [f"stage {k}" for k in stages]

    def stacked(ax, key: str, values: list[str], colors: list, amount):
        bottom = np.zeros(len(stages))
        for v, c in zip(values, colors, strict=True):
            n = np.array([amount(s.filter((pl.col("stage") == k) & (pl.col(key) == v))) for k in stages])
            ax.bar(labels, n, bottom=bottom, color=c, label=v)
            bottom += n

    tier_colors = [TIER_COLORS[t] for t in TIER_ORDER]
    stacked(axes[0], "tier", list(TIER_ORDER), tier_colors, lambda g: g.height)
    axes[0].set_ylabel("rows in the stage file")
    axes[0].set_title(f"Rows per tier ({d.plan.schedule if d.plan else ''} schedule)")
    axes[0].legend(frameon=False)
    stacked(axes[1], "tier", list(TIER_ORDER), tier_colors, lambda g: g["weight"].sum())
    axes[1].set_title("Sampling share per tier (stage start)")
    names = sorted(s["dataset"].unique().to_list())
    cmap = plt.get_cmap("tab10")
    stacked(axes[2], "dataset", names, [cmap(i % 10) for i in range(len(names))], lambda g: g["weight"].sum())
    axes[2].set_title("Sampling share per dataset (stage start)")
    axes[2].legend(frameon=False, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    for ax in axes[1:]:
        ax.set_ylim(0, 1.0)
    fig.tight_layout()
    return fig


FIGURES = {
    "iou_scatter.png": (
        fig_iou_scatter,
        "Each dot is one sample: the mean and the variance of the IoU of its G answers.",
    ),
    "s_diff_by_dataset.png": (fig_by_dataset, "Where each dataset's samples fall on the difficulty scale."),
    "s_diff_by_category.png": (fig_by_category, "Difficulty per object category."),
    "s_diff_by_condition.png": (fig_by_condition, "Difficulty per driving condition (weather, time of day)."),
    "heuristic_vs_model.png": (fig_heuristic, "Does the heuristic scorer rank samples like the model does?"),
    "stages.png": (fig_stages, "What each curriculum stage holds and how its datasets are mixed."),
}


# ----------------------------------------------------------------------------------------------
# files


def _write_if_changed(path: Path, data: bytes) -> bool:
    if path.exists() and path.read_bytes() == data:
        return False
    write_file_atomic(path, data)
    return True


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def summary_table(d: ReportData) -> list[tuple]:
    t = (
        d.rows.group_by("dataset")
        .agg(
            pl.len().alias("scored"),
            *[(pl.col("kept") & (pl.col("tier") == t)).sum().alias(t) for t in TIER_ORDER],
            (~pl.col("kept")).sum().alias("flagged"),
            pl.col("s_diff").mean().round(3).alias("mean S_diff"),
        )
        .sort("dataset")
    )
    return [tuple(t.columns), *t.iter_rows()]


def render_html(d: ReportData, images: list[tuple[str, str]], gallery_html: str = "") -> str:
    rows = summary_table(d)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r) + "</tr>" for r in rows[1:])
    reasons = d.rows.filter(~pl.col("kept")).group_by("filter_reason").len().sort("filter_reason")
    flagged = ", ".join(f"{r}: {n}" for r, n in reasons.iter_rows()) or "none"
    plan = ""
    if d.plan:
        plan = "<p>Manifests: {} schedule, {} stages, {} steps; from score run(s) {}.</p>".format(
            html.escape(d.plan.schedule),
            len(d.plan.stages),
            d.plan.total_steps,
            html.escape(", ".join(r.get("run_id", "?") for r in d.plan.source.get("score_runs", []))),
        )
    figs = "".join(
        f'<figure><img src="{html.escape(name)}" alt="{html.escape(name)}"><figcaption>{html.escape(cap)}'
        f"</figcaption></figure>"
        for name, cap in images
    )
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Difficulty report: {html.escape(_runs(d))}</title>
<style>
body {{ font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }} td, th {{ border: 1px solid #ccc; padding: 3px 9px; text-align: right; }}
td:first-child, th:first-child {{ text-align: left; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; }} figcaption {{ color: #555; font-size: 90%; }}
</style></head><body>
<h1>Difficulty report</h1>
<p>Score run(s) <code>{html.escape(", ".join(d.run_ids))}</code>: {d.rows.height} tiered samples. Flagged (kept = false): {html.escape(flagged)}.</p>
<p>{html.escape(d.selection.line())}</p>
{plan}
<table><tr>{head}</tr>{body}</table>
{gallery_html}{figs}
</body></html>
"""


@dataclass
class ReportOutcome:
    out_dir: Path
    files: list[Path]
    changed: list[str]
    gallery: GalleryOutcome | None = None
    selection: Selection | None = None  # the score runs pictured


def write(ws: Workspace, d: ReportData, cards: int = CAP) -> ReportOutcome:
    out = ws.root / "reports"
    out.mkdir(parents=True, exist_ok=True)
    files, changed, shown = [], [], []
    for name, (make, caption) in FIGURES.items():
        if name == "stages.png" and d.stages is None:
            continue
        path = out / name
        if _write_if_changed(path, _png(make(d))):
            changed.append(name)
        files.append(path)
        shown.append((name, caption))
    g = gallery.write(ws, d.selection, out, cards) if cards > 0 else None
    index = out / "index.html"
    if _write_if_changed(index, render_html(d, shown, gallery.index_html(g, cards) if g else "").encode()):
        changed.append(index.name)
    files.append(index)
    return ReportOutcome(out, files, changed, g, d.selection)


def run_report(
    ws: Workspace, run_ids: Sequence[str] = (), cards: int = CAP, model: str | None = None
) -> ReportOutcome:
    """The pictures, the gallery (``cards`` a page at most; 0: none) and index.html."""
    return write(ws, load(ws, run_ids, model), cards)
