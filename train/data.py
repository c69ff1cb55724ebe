"""Training and evaluation data: manifest rows (self-contained: image path, size, prompt, boxes).

Manifests come from `curate manifest` (stage files). ``from_workspace`` builds the same rows
straight from the workspace's ``samples`` table (tier "none"), for SFT and evaluation on a
dataset/split that was never scored.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

import data_schemas as ds
from core.errors import CurateError
from core.samples import select_samples


class DataError(CurateError):
    """Unusable training data (missing columns, missing images): reported as one line."""


@dataclass(frozen=True)
class Example:
    sample_id: str
    dataset: str
    split: str
    task: str
    image_path: str
    width: int
    height: int
    prompt_text: str
    category: str | None
    boxes: list[list[float]]
    tier: str
    s_diff: float
    stage: int
    weight: float


def _examples(table: pa.Table) -> list[Example]:
    return [Example(**{k: r[k] for k in ds.MANIFEST.names}) for r in table.to_pylist()]


def load_manifest(path: str | os.PathLike, check_images: bool = True) -> list[Example]:
    """Read one manifest file, failing with one line on a missing file, columns or images."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: manifest not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise DataError(f"{path}: not a readable Parquet manifest: {e}") from None
    missing = [n for n in ds.MANIFEST.names if n not in table.column_names]
    if missing:
        raise DataError(f"{path}: manifest lacks columns {', '.join(missing)}")
    try:
        table = ds.conform(table, ds.MANIFEST)
    except (ValueError, pa.ArrowException) as e:
        raise DataError(f"{path}: {e}") from None
    rows = _examples(table)
    if check_images:
        check_image_paths(rows, str(path))
    return rows


def check_image_paths(rows: list[Example], where: str) -> None:
    absent = [r for r in rows if not os.path.isfile(r.image_path)]
    if absent:
        raise DataError(
            f"{where}: {len(absent)} of {len(rows)} images missing (first: {absent[0].image_path} "
            f"for sample {absent[0].sample_id})"
        )


# A sample that was never scored, as a manifest row: tier "none", stage 0, weight 1.
UNCURATED = {
    "tier": ("none", pa.string()),
    "s_diff": (0.0, pa.float64()),
    "stage": (0, pa.int32()),
    "weight": (1.0, pa.float64()),
}


def _rows(ws, dataset: str | None, split: str | None, task: str | None, check_images: bool) -> list[Example]:
    with ws.connect(read_only=True) as con:
        table = select_samples(con, dataset, split, task)
    n = table.num_rows
    for name, (value, kind) in UNCURATED.items():
        table = table.append_column(name, pa.array([value] * n, kind))
    rows = _examples(ds.conform(table, ds.MANIFEST))
    if check_images:
        check_image_paths(rows, f"dataset {dataset} split {split}")
    return rows


def from_workspace(ws, dataset: str | None, split: str | None, task: str | None = None, check_images=True):
    """Manifest rows for every sample of ``dataset``/``split`` in the workspace database."""
    rows = _rows(ws, dataset, split, task, check_images)
    if not rows:
        raise DataError(f"{ws.db_path}: no samples for dataset={dataset} split={split} task={task}")
    return rows


def samples_of(ws, sets, check_images: bool = True) -> list[Example]:
    """Every sample of the ``(dataset, split)`` pairs of ``sets``, in order; a pair without samples
    (a split that dataset does not have, a tiny benchmark's empty split) adds none, where
    ``from_workspace`` refuses it."""
    return [r for d, sp in sets for r in _rows(ws, d, sp, None, check_images)]
