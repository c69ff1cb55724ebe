"""RefCOCO, RefCOCO+, RefCOCOg in the refer toolkit's layout: ``instances.json`` + ``refs(<splitBy>).p``.

``--root`` is the folder holding both files (``<root>/<dataset>/`` is also accepted, the layout the
toolkit downloads into); ``--ann`` may name the refs pickle directly, ``instances.json`` then sits
beside it unless ``--root`` says otherwise. ``--split-by`` picks the pickle (default ``unc`` for
RefCOCO / RefCOCO+, ``umd`` for RefCOCOg). Images: ``--images`` (COCO train2014), else
``<root>/images`` when it exists, else the root itself.

What becomes a record:
- expressions: one per (ref, sentence) of the selected refs. ``--split NAME`` selects refs whose
  split equals NAME exactly (the toolkit's substring match would let ``testA`` pick ``testAB``);
  refs of other splits are not records of this conversion (a ref whose split cannot be read is,
  and is rejected: it might belong to the selected split). Text is ``sent`` (``raw`` when ``sent``
  is missing or blank), non-ASCII kept. A ref or sentence that cannot be read is rejected
  (``malformed_ref`` / ``malformed_sentence``); a ref whose annotation lies in another image than
  the ref says is rejected (``image_mismatch``). Everything else (an ``ann_id`` missing from
  ``instances.json``, rejected boxes, duplicate sentence ids) is the core's decision.
- images and objects: only the images the selected refs name and only the annotations they refer
  to. The rest of ``instances.json`` is irrelevant to REC, and keeping it would not be harmless:
  the core keeps the first of two identical boxes, so an unreferenced duplicate could knock out
  the referred one. Entries too malformed to tell their id are still passed on, so the core
  rejects them rather than dropping them silently.
- an image's split is its refs' split when they all agree, else ``mixed`` (unc/umd splits are
  image-disjoint, so ``mixed`` flags an inconsistent pickle). A ref's ``file_name`` is not a real
  file (COCO name + ``_<ann_id>``): images are always resolved through ``instances.json``.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from curate.convert.coco import as_id, load_json, read_coco
from curate.convert.core import Collector, ConvertError
from curate.safe_pickle import safe_load

DEFAULT_SPLIT_BY = {"refcoco": "unc", "refcoco+": "unc", "refcocog": "umd"}
MIXED = "mixed"  # image split when its refs disagree
_SPLIT_BY_RE = re.compile(r"[A-Za-z0-9_-]+")


def reader(name: str):
    """The registry's reader for one of ``refcoco``, ``refcoco+``, ``refcocog``."""
    if name not in DEFAULT_SPLIT_BY:
        raise ValueError(f"not a refer dataset: {name!r}")

    def read(
        root: Path | None,
        images: Path | None,
        split: str | None,
        ann: Path | None = None,
        split_by: str | None = None,
        **_: Any,
    ) -> Collector:
        return read_refer(name, root, images, split, ann, split_by)

    read.__name__ = read.__qualname__ = "read_" + name.replace("+", "_plus")
    return read


# ----------------------------------------------------------------------------------------------
# locating and loading the two files


def locate(dataset: str, root: Path | None, ann: Path | None, split_by: str | None) -> tuple[Path, Path]:
    """(folder holding instances.json, refs pickle), or a one-line ConvertError."""
    split_by = split_by or DEFAULT_SPLIT_BY[dataset]
    if not _SPLIT_BY_RE.fullmatch(split_by):
        raise ConvertError(f"--split-by {split_by!r}: expected a name such as unc, umd or google")
    if ann is not None:
        if not ann.is_file():
            raise ConvertError(f"{ann}: refs pickle not found")
        return (root or ann.parent), ann
    assert root is not None  # convert() demands --root or --ann
    if not (root / "instances.json").exists() and (root / dataset / "instances.json").exists():
        root = root / dataset
    pickle_path = root / f"refs({split_by}).p"
    if pickle_path.is_dir():
        raise ConvertError(f"{pickle_path}: is a directory, expected a refs pickle")
    if not pickle_path.is_file():
        present = sorted(p.name for p in root.glob("refs(*).p"))
        raise ConvertError(
            f"{pickle_path}: no such refs pickle for --split-by {split_by} "
            f"(present in {root}: {', '.join(present) or 'none'})"
        )
    return root, pickle_path


def load_refs(path: Path) -> list:
    try:
        refs = safe_load(path)
    except IsADirectoryError:
        raise ConvertError(f"{path}: is a directory, expected a refs pickle") from None
    except OSError as e:
        raise ConvertError(f"{path}: cannot read: {e.strerror or e}") from None
    except ValueError as e:  # UnsafePickleError / BadPickleError: already one line
        raise ConvertError(f"{path}: {e}") from None
    if not isinstance(refs, list):
        raise ConvertError(f"{path}: expected a list of refs, got {type(refs).__name__}")
    return refs


# ----------------------------------------------------------------------------------------------
# refs


def _detail(obj: Any) -> str:
    """JSON of a raw record for the rejects table; never fails on odd pickled values."""
    try:
        return json.dumps(obj, ensure_ascii=False, default=repr)[:2000]
    except (ValueError, TypeError, RecursionError):  # cyclic or absurdly nested
        try:
            return repr(obj)[:2000]
        except RecursionError:
            return f"<{type(obj).__name__}>"


def _sentence_text(s: dict) -> str | None:
    """``sent``, else ``raw``; a blank string is kept (the core rejects it as empty_expression)."""
    texts = [s.get(k) for k in ("sent", "raw") if isinstance(s.get(k), str)]
    return next((t for t in texts if t.strip()), texts[0] if texts else None)


@dataclass
class _Ref:
    key: str  # how rejects name it
    ann_id: str
    image_id: str
    split: str
    sentences: list[tuple[str, str]] = field(default_factory=list)  # (sent_id, text)


def _parse_ref(col: Collector, source: str, i: int, ref: Any, split: str | None) -> _Ref | None:
    """A selected, readable ref; rejects what cannot be read; None for refs of other splits."""
    if isinstance(ref, dict) and isinstance(ref.get("split"), str) and split is not None:
        if ref["split"] != split:  # exact match: testA never selects testAB
            col.notes[f"refs of other splits than {split} (not converted)"] += 1
            return None
    if not isinstance(ref, dict):
        col.reject("expression", source, f"refs[{i}]", "malformed_ref", f"not a dict: {_detail(ref)}", split)
        return None
    key = f"ref {as_id(ref.get('ref_id')) or f'refs[{i}]'}"
    ann_id, image_id, rsplit = as_id(ref.get("ann_id")), as_id(ref.get("image_id")), ref.get("split")
    sentences = ref.get("sentences")
    problem = (
        "ann_id missing or not an id"
        if ann_id is None
        else "image_id missing or not an id"
        if image_id is None
        else "split missing or not a string"
        if not isinstance(rsplit, str) or not rsplit
        else "sentences missing or not a list"
        if not isinstance(sentences, list)
        else None
    )
    if problem:
        col.reject("expression", source, key, "malformed_ref", f"{problem}: {_detail(ref)}", split)
        return None
    parsed = _Ref(key, ann_id, image_id, rsplit)  # type: ignore[arg-type]
    sent_ids = ref.get("sent_ids") if isinstance(ref.get("sent_ids"), list) else []
    for j, s in enumerate(sentences):  # type: ignore[arg-type]
        sent_id = as_id(s.get("sent_id")) if isinstance(s, dict) else None
        if sent_id is None and isinstance(s, dict) and j < len(sent_ids) and len(sent_ids) == len(sentences):
            sent_id = as_id(sent_ids[j])  # the ref's own list, in sentence order
        text = _sentence_text(s) if isinstance(s, dict) else None
        if sent_id is None or text is None:
            problem = (
                "not a dict" if not isinstance(s, dict) else "no sent_id" if sent_id is None else "no text"
            )
            col.reject(
                "expression",
                source,
                f"{key} sentences[{j}]",
                "malformed_sentence",
                f"{problem}: {_detail(s)}",
                rsplit,
            )
            continue
        parsed.sentences.append((sent_id, text))
    return parsed


# ----------------------------------------------------------------------------------------------
# the reader


def read_refer(
    dataset: str,
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None,
    split_by: str | None,
) -> Collector:
    root, pickle_path = locate(dataset, root, ann, split_by)
    refs = load_refs(pickle_path)
    instances_path = root / "instances.json"
    data = load_json(instances_path)
    if not isinstance(data, dict):
        raise ConvertError(f"{instances_path}: expected a COCO json object, got {type(data).__name__}")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise ConvertError(f"{instances_path}: COCO json has no '{key}' list")

    image_root = images or (root / "images" if (root / "images").is_dir() else root)
    col = Collector(dataset, image_root)
    source = pickle_path.name

    ann_image = {
        str(a["id"]): str(a["image_id"])
        for a in data["annotations"]
        if isinstance(a, dict) and "id" in a and "image_id" in a
    }
    wanted_anns: set[str] = set()
    image_splits: dict[str, set[str]] = defaultdict(set)
    for i, raw in enumerate(refs):
        ref = _parse_ref(col, source, i, raw, split)
        if ref is None:
            continue
        if not ref.sentences and isinstance(raw, dict) and not raw.get("sentences"):
            col.notes["refs without sentences"] += 1
        in_image = ann_image.get(ref.ann_id)
        if in_image is not None and in_image != ref.image_id:
            detail = f"ann {ref.ann_id} is in image {in_image}, the ref says image {ref.image_id}"
            for sent_id, _text in ref.sentences:
                col.reject("expression", source, sent_id, "image_mismatch", detail, ref.split)
            continue
        wanted_anns.add(ref.ann_id)
        image_splits[ref.image_id].add(ref.split)
        for sent_id, text in ref.sentences:
            col.add_expr(
                source=source,
                source_id=sent_id,
                image_source_id=ref.image_id,
                object_source_id=ref.ann_id,
                text=text,
                split=ref.split,
            )

    def keep(e: Any, ids: set[str], needs: tuple[str, ...]) -> bool:
        if not isinstance(e, dict) or any(k not in e for k in needs):
            return True  # malformed: let read_coco reject it with a reason
        return str(e["id"]) in ids

    wanted_images = set(image_splits)
    subset = {
        "images": [e for e in data["images"] if keep(e, wanted_images, ("id",))],
        "annotations": [e for e in data["annotations"] if keep(e, wanted_anns, ("id", "image_id"))],
        "categories": data["categories"],
    }
    read_coco(col, subset, instances_path.name, split or "all")
    splits = col.images["split"]
    for n, image_id in enumerate(col.images["source_id"]):
        s = image_splits.get(image_id, set())
        splits[n] = next(iter(s)) if len(s) == 1 else MIXED if s else (split or "all")
    return col
