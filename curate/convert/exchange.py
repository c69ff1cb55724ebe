"""What the two exchange formats share (VLM-R1 JSONL, ``vlmr1``; lmms-lab parquet, ``lmms``): other
projects' REC files, one box per expression and no category (every object is an ``object``).

Objects are deduplicated per (image, box to 0.01 px): two lines or rows about the same box share one
object (the core would otherwise reject the second as ``duplicate_box`` and lose its expression).

Splits: ``--split`` if given, else the split the file name names (``refcoco_testA.jsonl``,
``val-00000-of-00002.parquet``: a ``train``/``val``/``validation``/``test``/``testA``/``testB``
token), else ``all``. With ``--root`` (a folder of files) and ``--split``, only the files whose
name names that split are read (all of them if no file name names any split). An image used by
files of different splits gets the split ``mixed``; each expression keeps its own file's split.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from curate.convert.coco import split_from_name
from curate.convert.core import Collector, ConvertError, stable_id

CATEGORY = "object"  # neither format names categories
MIXED = "mixed"

# ----------------------------------------------------------------------------------------------
# shared helpers


def files_with_splits(files: list[Path], split: str | None, from_root: Path | None) -> list[tuple[Path, str]]:
    if split is None:
        return [(f, split_from_name(f.name) or "all") for f in files]
    if from_root is None:  # --ann: --split names what the files hold
        return [(f, split) for f in files]
    named = [(f, split_from_name(f.name)) for f in files]
    chosen = [(f, split) for f, s in named if s == split]
    if not chosen and any(s for _, s in named):
        found = sorted({s for _, s in named if s})
        raise ConvertError(f"{from_root}: no file for split '{split}' (file names name: {', '.join(found)})")
    return chosen or [(f, split) for f in files]


def _box_key(image: str, box: tuple[float, float, float, float]) -> str:
    return stable_id(image, *(f"{v:.2f}" for v in box))


def _split_of(splits: set[str]) -> str:
    return next(iter(splits)) if len(splits) == 1 else MIXED


class Targets:
    """One image record per image key and one object per (image, box): what both formats share."""

    def __init__(self, col: Collector):
        self.col = col
        self.image_splits: dict[str, set[str]] = {}
        self.image_files: dict[str, str] = {}
        self.sizes: dict[str, tuple[float, float]] = {}  # records that carry width/height
        self.objects: set[str] = set()

    def object_for(self, image: str, box, split: str, source: str, iscrowd: bool = False) -> str:
        self.image_splits.setdefault(image, set()).add(split)
        key = _box_key(image, box)
        if key not in self.objects:
            self.objects.add(key)
            self.col.add_object(
                source=source,
                source_id=key,
                image_source_id=image,
                category=CATEGORY,
                x1=box[0],
                y1=box[1],
                x2=box[2],
                y2=box[3],
                iscrowd=iscrowd,
                ignored=False,
            )
        return key

    def emit_images(self, source_of: dict[str, str]) -> None:
        # sizes the records lack are left to the core (--image-size, else the image headers)
        for image, splits in self.image_splits.items():
            w, h = self.sizes.get(image, (None, None))
            self.col.add_image(
                source=source_of[image],
                source_id=image,
                split=_split_of(splits),
                file_name=self.image_files.get(image, image),
                width=w,
                height=h,
            )


def record_json(v: Any) -> str:
    """A raw record for a reject's detail: json, cut at 1,500 characters."""
    return json.dumps(v, ensure_ascii=False, default=repr)[:1500]
