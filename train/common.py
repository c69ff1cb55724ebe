"""Pieces the SFT and GRPO recipes share: the LR schedule, requests and padding, image cache, seeding.
(Which rows a step draws is ``train.curriculum``'s, for both.)"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import torch

from train.data import Example


def lr_at(step: int, total: int, peak: float, warmup_frac: float = 0.1, min_ratio: float = 0.0) -> float:
    """Linear warm-up over ``warmup_frac * total`` steps, then cosine decay to ``min_ratio * peak``
    (the paper's 10% warm-up then cosine). ``step`` counts from 0."""
    warm = max(1, round(warmup_frac * total)) if warmup_frac > 0 else 0
    if step < warm:
        return peak * (step + 1) / warm
    progress = (step - warm) / max(1, total - warm)
    return peak * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@lru_cache(maxsize=4096)
def load_rgb(path: str):
    from PIL import Image

    with Image.open(path) as im:
        return im.convert("RGB")


def gt_boxes(e: Example) -> np.ndarray:
    """[N, 4] float64 ground-truth boxes of an example (N may be 0)."""
    return np.asarray(e.boxes if e.boxes is not None else [], dtype=np.float64).reshape(-1, 4)


def requests_for(batch: Sequence[Example], load=load_rgb):
    """Backend requests for manifest rows; ``load(path)`` opens each image (RGB)."""
    from curate.models.backend import Request

    return [
        Request(
            image=load(e.image_path),
            width=e.width,
            height=e.height,
            task=e.task,
            prompt_text=e.prompt_text,
            category=e.category,
            boxes=gt_boxes(e),
            key=e.sample_id,
        )
        for e in batch
    ]


def pad_right(seqs: Sequence[Sequence[int]], pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[N, T] ids and bool mask from ragged token lists (right padding)."""
    t = max((len(s) for s in seqs), default=0)
    ids = torch.full((len(seqs), t), pad_id, dtype=torch.long)
    mask = torch.zeros((len(seqs), t), dtype=torch.bool)
    for i, s in enumerate(seqs):
        ids[i, : len(s)] = torch.tensor(list(s), dtype=torch.long)
        mask[i, : len(s)] = True
    return ids, mask
