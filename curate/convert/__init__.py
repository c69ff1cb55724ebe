"""`curate convert`: one reader per source format, one shared validation core (``core``).

A reader takes ``(root, images, split, ann, split_by)`` and returns a ``Collector`` of raw rows;
``convert`` validates them and ``write`` stores the result in the workspace. ``write`` refuses a
conversion that kept no record at all (a placeholder file, every image missing): it would replace
the dataset's earlier rows with nothing.
"""

from __future__ import annotations

import importlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import pyarrow as pa

import data_schemas as ds
from curate.convert.core import Collector, ConvertError, ConvertOptions, ConvertResult, build
from curate.workspace import Workspace, now, to_json

Reader = Callable[..., Collector]


@dataclass(frozen=True)
class Format:
    module: str  # curate.convert.<module>
    reader: str  # function name, or "reader:<name>" for a factory taking the dataset name
    detection: bool  # emits ground + templated rec samples

    def load(self) -> Reader:
        # imported on use, so a dataset's reader never needs another format's dependencies
        mod = importlib.import_module(f"curate.convert.{self.module}")
        if self.reader.startswith("reader:"):
            return mod.reader(self.reader.split(":", 1)[1])
        return getattr(mod, self.reader)


FORMATS: dict[str, Format] = {
    "refcoco": Format("refer", "reader:refcoco", detection=False),
    "refcoco+": Format("refer", "reader:refcoco+", detection=False),
    "refcocog": Format("refer", "reader:refcocog", detection=False),
    "coda": Format("coco", "read_coda", detection=True),
    "bdd100k": Format("bdd", "read_bdd", detection=True),
    "cctsdb": Format("cctsdb", "read_cctsdb", detection=True),
    "vlmr1-jsonl": Format("vlmr1", "read_vlmr1", detection=False),
    "lmms-parquet": Format("lmms", "read_lmms", detection=False),
}
DATASETS = tuple(FORMATS)


def convert(
    dataset: str,
    root: Path | None = None,
    *,
    images: Path | None = None,
    ann: Path | None = None,
    split: str | None = None,
    split_by: str | None = None,
    options: ConvertOptions = ConvertOptions(),
    extra: dict[str, Any] | None = None,
) -> ConvertResult:
    """Read one dataset in its publisher's format and validate it (no workspace I/O)."""
    fmt = FORMATS.get(dataset)
    if fmt is None:
        raise ConvertError(f"unknown dataset '{dataset}' (choose from {', '.join(DATASETS)})")
    if root is None and ann is None:
        raise ConvertError(f"{dataset}: give --root DIR or --ann FILE")
    if root is not None and not Path(root).is_dir():
        raise ConvertError(f"{root}: dataset root is not a directory")
    extra = dict(extra or {})
    if extra.get("image_size") is not None:  # every reader's images, through the core
        extra["image_size"] = image_size(extra["image_size"])
        options = replace(options, image_size=extra["image_size"])
    col = fmt.load()(
        root=Path(root) if root else None,
        images=Path(images) if images else None,
        split=split,
        ann=Path(ann) if ann else None,
        split_by=split_by,
        options=options,
        **extra,
    )
    return build(col, options, detection=fmt.detection)


def image_size(value: Any) -> tuple[float, float]:
    """``--image-size`` as (width, height), or one line saying what is wrong with it."""
    vals = list(value) if isinstance(value, list | tuple) else []
    ok = len(vals) == 2 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0 for v in vals
    )
    if not ok:
        raise ConvertError(f"--image-size must be two positive numbers WIDTH HEIGHT, got {value!r}")
    return float(vals[0]), float(vals[1])


def require_usable(result: ConvertResult) -> None:
    """One line naming the files when a conversion kept no record: nothing may replace earlier rows."""
    if result.usable:
        return
    parts = []
    for kind, c in result.counts.items():
        if c["in"]:
            why = ", ".join(f"{r} {n}" for r, n in result.by_reason.get(kind, {}).items())
            parts.append(f"{c['in']} {kind} record(s), all rejected ({why})")
    reasons = {r for rs in result.by_reason.values() for r in rs}
    hint = ""
    if "missing_image" in reasons:
        hint = "; give --images DIR, or --no-check-images"
    elif "missing_size" in reasons:
        hint = "; give --image-size WxH, or the images"
    what = "; ".join(parts) if parts else "no record in it"
    names = ", ".join(result.sources) or result.dataset
    raise ConvertError(f"{names}: no usable record ({what}){hint}; nothing written")


def write(ws: Workspace, result: ConvertResult, options: ConvertOptions, started_at: datetime) -> None:
    """Store a conversion: the dataset's Parquet files, its DuckDB rows and its ``convert_runs``
    (whose ``options`` JSON also holds the reader's ``notes``, e.g. ``voc_filename_from_stem``)."""
    require_usable(result)
    finished = now()
    recorded = json.loads((result.options or options).as_json())
    if result.notes:
        recorded["notes"] = result.notes
    runs = []
    splits = result.splits or ["all"]
    for kind, c in result.counts.items():
        runs.append(
            dict(
                dataset=result.dataset,
                split="+".join(splits),  # counts cover the whole conversion
                source=",".join(result.sources),
                started_at=started_at,
                finished_at=finished,
                kind=kind,
                n_in=c["in"],
                n_out=c["out"],
                n_rejected=c["rejected"],
                rejected_by_reason=to_json(result.by_reason.get(kind, {})),
                options=json.dumps(recorded, sort_keys=True),
            )
        )
    ws.replace_dataset(
        result.dataset,
        splits,
        {
            "images": result.images,
            "objects": result.objects,
            "samples": result.samples,
            "rejects": result.rejects,
            "convert_runs": pa.Table.from_pylist(runs, schema=ds.CONVERT_RUNS),
        },
    )


__all__ = [
    "DATASETS",
    "ConvertError",
    "ConvertOptions",
    "ConvertResult",
    "convert",
    "image_size",
    "require_usable",
    "write",
]
