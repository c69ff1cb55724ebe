"""Samples with their images, as the model stages read them: one query, one image loader, one
request builder (`curate score`, `train sft/run/eval` and the benchmarks share them)."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from core.models.protocol import Request

# Every sample of the workspace with its image's path and size, optionally one dataset/split/task.
SAMPLES_SQL = """
SELECT s.sample_id, s.dataset, s.split, s.task, s.prompt_text, s.category, s.boxes,
       i.image_root || '/' || i.file_name AS image_path, i.width, i.height
FROM samples s JOIN images i USING (image_id)
WHERE ($dataset IS NULL OR s.dataset = $dataset) AND ($split IS NULL OR s.split = $split)
  AND ($task IS NULL OR s.task = $task)
ORDER BY s.sample_id
"""

IMAGE_ERRORS = (OSError, UnidentifiedImageError, ValueError)  # what opening a bad image raises


def select_samples(con, dataset: str | None = None, split: str | None = None, task: str | None = None):
    """``SAMPLES_SQL`` on an open DuckDB connection, as an Arrow table."""
    params = {"dataset": dataset, "split": split, "task": task}
    return con.sql(SAMPLES_SQL, params=params).to_arrow_table()


def open_rgb(path: str) -> Image.Image:
    """The image at ``path`` in RGB; raises one of ``IMAGE_ERRORS`` (FileNotFoundError if absent)."""
    with Image.open(path) as im:
        return im.convert("RGB")


# The training loops see each image many times: they keep the last few thousand decoded.
load_rgb = lru_cache(maxsize=4096)(open_rgb)


def load_image(path: str):
    """(RGB image, None) or (None, reason): ``missing_image`` or ``corrupt_image: <error type>``."""
    try:
        return open_rgb(path), None
    except FileNotFoundError:
        return None, "missing_image"
    except IMAGE_ERRORS as e:
        return None, f"corrupt_image: {type(e).__name__}"


def gt_boxes(boxes: Any) -> np.ndarray:
    """[N, 4] float64 ground-truth boxes (N may be 0; None is none)."""
    return np.asarray(boxes if boxes is not None else [], dtype=np.float64).reshape(-1, 4)


def request_for(sample: Any, image: Any) -> Request:
    """The backend request of a sample (a manifest ``Example`` or a row dict of ``SAMPLES_SQL``)."""
    get = sample.get if isinstance(sample, dict) else lambda k: getattr(sample, k)
    return Request(
        image=image,
        width=int(get("width")),
        height=int(get("height")),
        task=get("task"),
        prompt_text=get("prompt_text"),
        category=get("category"),
        boxes=gt_boxes(get("boxes")),
        key=get("sample_id"),
    )


def requests_for(samples, load=load_rgb) -> list[Request]:
    """Backend requests for samples; ``load(path)`` opens each image (RGB)."""
    return [request_for(s, load(s["image_path"] if isinstance(s, dict) else s.image_path)) for s in samples]
