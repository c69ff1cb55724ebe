"""COCO-format json (CODA, the refer toolkit's ``instances.json``): shared reading helpers + CODA.

CODA specifics (formats.md): ``period`` (day/night) becomes ``timeofday``; ``weather`` and
``corner_case`` are kept; CODA Base frames have no ``corner_case`` (null). Category names always come
from the file's own ``categories`` (lower-cased; the source's misspelling ``suitcace`` is shown as
``suitcase``); an id absent from them is ``unknown_category`` with the id in the reject's detail.
``iscrowd`` may be the boolean ``false``. Boxes are xywh pixels -> xyxy. Optional annotation keys
other COCO writers add are kept: ``occluded`` / ``truncated`` (BDD100K's COCO export) and mmdet's
``ignore`` flag (as ``ignored``: never a target).

Where things are: ``--root R`` holds ``annotations.json`` (or ``corner_case.json``) and ``images/``;
with ``--ann FILE`` alone the images default to ``images/`` beside the file, else the file's folder.
The split is ``--split``, else with ``--root`` the folder's name (``CODA/val``), else with ``--ann``
the split the file name names (``instances_val2017.json``), else its folder's name when that whole
name is a split word (``CODA/val/annotations.json``), else ``all``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import msgspec

from curate.convert.core import Collector, ConvertError, ConvertOptions

CATEGORY_FIXES = {"suitcace": "suitcase", "mandatoty": "mandatory"}


def normalise_category(name: Any) -> str | None:
    if not isinstance(name, str) or not name.strip():
        return None
    n = " ".join(name.strip().lower().split())
    return CATEGORY_FIXES.get(n, n)


def read_file_bytes(path: Path, what: str = "a json file", allow_empty: bool = False) -> bytes:
    """The bytes of an annotation file (a leading UTF-8 BOM dropped), or one line naming the file
    and the problem. An empty (or blank) file is such a problem unless ``allow_empty``."""
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise ConvertError(f"{path}: is a directory, expected {what}") from None
    except FileNotFoundError:
        raise ConvertError(f"{path}: file not found") from None
    except OSError as e:
        raise ConvertError(f"{path}: cannot read: {e.strerror}") from None
    data = data.removeprefix(b"\xef\xbb\xbf")  # a BOM some editors write
    if not allow_empty and not data.strip():
        raise ConvertError(f"{path}: empty file")
    return data


def load_json(path: Path) -> Any:
    """Parse a json file, failing with one line naming the file and the problem."""
    data = read_file_bytes(path)
    try:
        return msgspec.json.decode(data)
    except msgspec.DecodeError as e:
        # Python's json.dump writes NaN/Infinity, which strict parsers refuse: accept such files
        # (their boxes are then rejected as bad_box) rather than losing the whole file.
        try:
            return json.loads(data)
        except (ValueError, RecursionError):
            raise ConvertError(f"{path}: not valid json: {e}") from None


def as_number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v)


def xywh_to_xyxy(bbox: Any) -> tuple[float, float, float, float] | None:
    if not isinstance(bbox, list | tuple) or len(bbox) != 4:
        return None
    vals = [as_number(v) for v in bbox]
    if any(v is None for v in vals):
        return None
    x, y, w, h = vals  # type: ignore[misc]
    return x, y, x + w, y + h


def as_id(v: Any) -> str | None:
    """An integer or non-blank string id as a string; None for anything else (bools included)."""
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    if isinstance(v, str) and v.strip():
        return v.strip()
    return None


def as_bool(v: Any) -> bool | None:
    if v is None:
        return None
    if isinstance(v, bool):
        return v
    if isinstance(v, int | float) and not (isinstance(v, float) and math.isnan(v)):
        return bool(v)
    if isinstance(v, str) and v.strip().lower() in ("true", "1", "yes", "false", "0", "no"):
        return v.strip().lower() in ("true", "1", "yes")
    return None


def read_coco(
    col: Collector,
    data: Any,
    source: str,
    split: str,
    *,
    image_fields: dict[str, str] | None = None,
    corner_case: bool = False,
) -> dict[Any, str | None]:
    """Collect a COCO dict's images and annotations; returns {category_id: name}.

    ``image_fields`` maps our image columns to the file's keys (CODA: timeofday <- period).
    """
    if not isinstance(data, dict):
        raise ConvertError(f"{source}: expected a COCO json object, got {type(data).__name__}")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise ConvertError(f"{source}: COCO json has no '{key}' list")
    cats: dict[Any, str | None] = {}
    for i, c in enumerate(data["categories"]):
        if isinstance(c, dict) and "id" in c:
            cats[c["id"]] = normalise_category(c.get("name"))
        else:
            col.reject("file", source, f"categories[{i}]", "bad_category_record", c, split)
    image_fields = image_fields or {}
    for i, im in enumerate(data["images"]):
        if not isinstance(im, dict) or "id" not in im or not isinstance(im.get("file_name"), str):
            col.reject("image", source, f"images[{i}]", "malformed_record", im, split)
            continue
        extra = {k: im.get(v) for k, v in image_fields.items()}
        col.add_image(
            source=source,
            source_id=str(im["id"]),
            split=split,
            file_name=im["file_name"],
            width=as_number(im.get("width")),
            height=as_number(im.get("height")),
            **{k: (str(v).lower() if v is not None else None) for k, v in extra.items()},
        )
    for i, a in enumerate(data["annotations"]):
        if not isinstance(a, dict) or "id" not in a or "image_id" not in a:
            col.reject("object", source, f"annotations[{i}]", "malformed_record", a, split)
            continue
        box = xywh_to_xyxy(a.get("bbox"))
        if box is None:
            col.reject("object", source, a["id"], "bad_box", a, split)
            continue
        col.add_object(
            source=source,
            source_id=str(a["id"]),
            image_source_id=str(a["image_id"]),
            category=cats.get(a.get("category_id")),
            source_category=None if a.get("category_id") is None else str(a.get("category_id")),
            x1=box[0],
            y1=box[1],
            x2=box[2],
            y2=box[3],
            iscrowd=bool(as_bool(a.get("iscrowd")) or False),
            occluded=as_bool(a.get("occluded")),
            truncated=as_bool(a.get("truncated")),
            corner_case=as_bool(a.get("corner_case")) if corner_case else None,
            ignored=bool(as_bool(a.get("ignore")) or as_bool(a.get("ignored"))),
        )
    return cats


_SPLIT_WORDS = {"train": "train", "val": "val", "validation": "val", "test": "test"}
_SPLIT_WORDS |= {"testa": "testA", "testb": "testB"}


def split_from_name(name: str) -> str | None:
    """The split a file or folder name names (first matching word of its stem: ``refcoco_testA``,
    ``val-00000-of-00002``, ``instances_val2017``, ``base-val-1500``), or None."""
    stem = name.split(".", 1)[0]
    for token in re.split(r"[^A-Za-z0-9]+", stem):
        word = re.sub(r"(?<=[a-z])(19|20)\d\d$", "", token.lower())  # val2017 -> val
        if word in _SPLIT_WORDS:
            return _SPLIT_WORDS[word]
    return None


def split_from_root(root: Path, split: str | None) -> str:
    return split or root.resolve().name or "all"


def split_from_folder(folder: Path) -> str | None:
    """The split a folder *is* (``CODA/val``, ``box_track_20/train``, ``val2017``): its whole name
    must be a split word, so ``test_run_3`` or ``downloads`` name none."""
    word = re.sub(r"(?<=[a-z])(19|20)\d\d$", "", folder.resolve().name.lower())
    return _SPLIT_WORDS.get(word)


def split_for_ann(ann: Path, split: str | None) -> str:
    """``--ann`` without ``--split``: what the file name says, else its folder when that is a split
    word, else ``all`` (never an arbitrary folder name such as ``downloads``)."""
    return split or split_from_name(ann.name) or split_from_folder(ann.parent) or "all"


def read_coda(
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None = None,
    options: ConvertOptions | None = None,
    **_,
) -> Collector:
    """``--root CODA/val`` (annotations.json + images/), or ``--ann`` a CODA json directly."""
    if ann is None:
        assert root is not None  # convert() demands --root or --ann
        ann = next((root / n for n in ("annotations.json", "corner_case.json") if (root / n).exists()), None)
        if ann is None:
            raise ConvertError(f"{root}: no annotations.json (or corner_case.json) in the CODA root")
        split = split_from_root(root, split)
    else:
        split = split_for_ann(ann, split)
    base = root if root is not None else ann.parent
    if images is None:
        images = base / "images" if (base / "images").is_dir() or root is not None else base
    elif not images.is_dir() and (options is None or options.check_images):
        raise ConvertError(f"{images}: image folder is not a directory")
    col = Collector("coda", images)
    read_coco(
        col,
        load_json(ann),
        ann.name,
        split,
        image_fields={"weather": "weather", "timeofday": "period"},
        corner_case=True,
    )
    return col
