"""PNG curves of a training run's metrics.jsonl (written at the end of `train run`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

# (metric, title): the panels of curves.png, in reading order
PANELS = (
    ("reward", "reward (alpha IoU + beta format)"),
    ("iou", "IoU"),
    ("format", "format rate"),
    ("kl", "KL to reference (k3)"),
    ("clip_frac", "clipped token fraction"),
    ("grad_norm", "gradient norm (before clipping)"),
    ("grad_var", "policy-gradient variance (across micro-batches)"),
    ("zero_spread", "zero-spread group fraction"),
    ("lr", "learning rate"),
    ("completion_len", "completion length (tokens)"),
    ("loss", "loss"),
    ("samples_per_s", "completions / s"),
)


def read_metrics(path: str | Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def smooth(values: list[float], window: int) -> list[float]:
    """Trailing moving average that skips missing values (None/NaN)."""
    out, buf = [], []
    for v in values:
        if v is not None and math.isfinite(v):
            buf.append(v)
        buf = buf[-window:]
        out.append(sum(buf) / len(buf) if buf else float("nan"))
    return out


def plot_metrics(metrics: str | Path | list[dict], out_dir: str | Path) -> list[Path]:
    """curves.png (every panel) and reward.png (reward and IoU, raw and smoothed); returns paths."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on training machines
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics) if not isinstance(metrics, list) else metrics
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not rows:
        return []
    steps = [r["step"] for r in rows]
    window = max(1, len(rows) // 20)

    def series(key):
        return [r.get(key) if r.get(key) is not None else float("nan") for r in rows]

    panels = [(k, t) for k, t in PANELS if any(r.get(k) is not None for r in rows)]
    cols = 3
    nrows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 2.8 * nrows), squeeze=False)
    for ax, (key, title) in zip(axes.flat, panels, strict=False):
        ys = series(key)
        ax.plot(steps, ys, lw=0.8, alpha=0.35, color="tab:blue")
        ax.plot(steps, smooth(ys, window), lw=1.6, color="tab:blue")
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    stages = [(r["step"], r.get("stage")) for r in rows]
    changes = [s for (s, st), (_, prev) in zip(stages[1:], stages[:-1], strict=True) if st != prev]
    for ax in list(axes.flat)[: len(panels)]:
        for s in changes:
            ax.axvline(s, color="grey", lw=0.8, ls="--")
    fig.suptitle("GRPO run (dashed: stage changes)", fontsize=10)
    fig.tight_layout()
    curves = out / "curves.png"
    fig.savefig(curves, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for key, color in (("reward", "tab:blue"), ("iou", "tab:orange")):
        ys = series(key)
        ax.plot(steps, ys, lw=0.8, alpha=0.3, color=color)
        ax.plot(steps, smooth(ys, window), lw=1.8, color=color, label=f"{key} (moving mean of {window})")
    ax.set_xlabel("step")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    reward = out / "reward.png"
    fig.savefig(reward, dpi=110)
    plt.close(fig)
    return [curves, reward]
