"""BDD100K detection labels: the 2018 ``bdd100k_labels_images_<split>.json`` and the 2020 det_20
(Scalabel) ``det_<split>.json``. Both are a list of frames (Scalabel may wrap it as ``{"frames": [...]}``)::

    {name, attributes: {weather, scene, timeofday}, labels: [{id, category, attributes, box2d}]}

Decisions (formats.md):

- Boxes: ``box2d`` x1,y1,x2,y2 float pixels is kept as is, read with an *exclusive* right/bottom
  edge like the rest of the project: area = (x2 - x1) * (y2 - y1), no +1 (Scalabel's COCO export
  adds 1; the older BDD converter does not). A zero-width box (x1 == x2) is ``degenerate_box``.
- Categories: the 10 det_20 classes; legacy names bike, motor, person, van, caravan are mapped;
  ``other person`` / ``other vehicle`` / ``trailer`` become pedestrian / car / truck with
  ``ignored=True``. Any other category with a box becomes null (the core rejects it as
  ``unknown_category``; the name is counted in ``notes``).
- Labels without ``box2d`` (lane, drivable area) are rejected ``no_box2d`` so they are counted;
  a frame without ``labels`` is an image with no objects.
- Attribute keys (label ``occluded``/``truncated``/``crowd``/``ignored``, frame
  ``weather``/``scene``/``timeofday``) are matched case-insensitively (``Occluded`` is seen in
  user files).
- Ids: BDD's own label ids are not promised to be unique across frames (int in 2018, str in
  det_20), so an object is ``<frame name>:<label index>``. Objects of a repeated frame name are rejected ``image_rejected``
  (the core rejects the repeated image as ``duplicate_id``).
- Sizes: labels carry none (det_20 may carry ``size``); without one the width/height stay null and
  the core reads the image header, unless ``image_size=(w, h)`` is given.

Speed: a det file holds 1.2M boxes, so the file is decoded straight into typed msgspec Structs and
the columns are filled in one tight loop. Only if the typed decode finds a record of the wrong
shape is the file decoded generically and validated record by record, rejecting bad ones.
"""

from __future__ import annotations

import gc
import json
import re
from pathlib import Path
from typing import Any

import msgspec

from curate.convert.coco import as_bool, as_number, normalise_category, read_file_bytes
from curate.convert.core import Collector, ConvertError, ConvertOptions

DET_CLASSES = (
    "pedestrian",
    "rider",
    "car",
    "truck",
    "bus",
    "train",
    "motorcycle",
    "bicycle",
    "traffic light",
    "traffic sign",
)
LEGACY_NAMES = {
    "bike": "bicycle",
    "motor": "motorcycle",
    "person": "pedestrian",
    "van": "car",
    "caravan": "car",
}
IGNORED_CLASSES = {"other person": "pedestrian", "other vehicle": "car", "trailer": "truck"}

_LABEL_KEYS = ("occluded", "truncated", "crowd", "ignored")
_FRAME_KEYS = ("weather", "scene", "timeofday")
_SPLIT_RE = re.compile(r"(?:^|[_\-.])(train|val|test)(?:$|[_\-.])")


# ----------------------------------------------------------------------------------------------
# the typed shape of a frame (unknown keys such as timestamp, poly2d, manualShape are skipped)


class Box2D(msgspec.Struct, gc=False):
    x1: float
    y1: float
    x2: float
    y2: float


class Label(msgspec.Struct):
    category: str | None = None
    attributes: dict[str, Any] | None = None
    box2d: Box2D | None = None


class Size(msgspec.Struct, gc=False):
    width: float
    height: float


class Frame(msgspec.Struct):
    name: str
    attributes: dict[str, Any] | None = None
    labels: list[Label] | None = None
    size: Size | None = None


class FrameSet(msgspec.Struct):  # Scalabel's dataset wrapper {"frames": [...], "config": ...}
    frames: list[Frame]


_DECODER = msgspec.json.Decoder(list[Frame] | FrameSet)


# ----------------------------------------------------------------------------------------------
# categories and attributes


def map_category(raw: Any) -> tuple[str | None, bool]:
    """(det_20 class or None, ignored) for a BDD category name of either release."""
    name = normalise_category(raw)
    if name is None:
        return None, False
    if name in IGNORED_CLASSES:
        return IGNORED_CLASSES[name], True
    name = LEGACY_NAMES.get(name, name)
    return (name, False) if name in DET_CLASSES else (None, False)


def _lower_keys(attrs: dict[str, Any], wanted: tuple[str, ...]) -> dict[str, Any]:
    """The wanted attributes, matching keys case-insensitively (exact lower-case key wins)."""
    out: dict[str, Any] = {}
    for k, v in attrs.items():
        if isinstance(k, str):
            kl = k.strip().lower()
            if kl in wanted and (kl not in out or k == kl):
                out[kl] = v
    return out


def _json(obj: Any) -> str:
    return msgspec.json.encode(obj).decode()


def _text(v: Any) -> str | None:
    if v is None:
        return None
    return v.strip().lower() if isinstance(v, str) else str(v).lower()


# ----------------------------------------------------------------------------------------------
# the hot loop


# A label the generic path already rejected keeps its place (object ids are label indices) as this
# stand-in: no box2d, so the hot loop only meets it in the rare no-box branch.
_SKIP = Label(category=None)


def _collect(
    col: Collector,
    frames: list[Frame],
    source: str,
    split: str,
    image_size: tuple[float, float] | None,
) -> None:
    """Append every frame and box to ``col`` (one pass; columns that are constant or nearly so are
    filled in bulk afterwards)."""
    img, obj = col.images, col.objects
    i_id, i_w, i_h = img["source_id"].append, img["width"].append, img["height"].append
    i_weather, i_time, i_scene = img["weather"].append, img["timeofday"].append, img["scene"].append
    o_id, o_cat, o_img_many = obj["source_id"].append, obj["category"].append, obj["image_source_id"].extend
    o_x1, o_y1, o_x2, o_y2 = obj["x1"].append, obj["y1"].append, obj["x2"].append, obj["y2"].append
    o_occ, o_trunc = obj["occluded"].append, obj["truncated"].append
    reject = col.reject
    cats: dict[Any, tuple[str | None, bool]] = {}
    no_box_detail: dict[Any, str] = {}
    special: list[tuple[int, bool, bool]] = []  # (row, iscrowd, ignored): rare, set after the loop
    seen: set[str] = set()
    W, H = image_size if image_size else (None, None)
    n = 0  # object rows so far

    for k in range(len(frames)):
        fr = frames[k]
        frames[k] = None  # type: ignore[call-overload]  # free each frame once read: lower peak memory
        name = fr.name
        i_id(name)
        if fr.size is not None:
            i_w(fr.size.width)
            i_h(fr.size.height)
        else:
            i_w(W)
            i_h(H)
        a = fr.attributes
        if a:
            weather, timeofday, scene = a.get("weather"), a.get("timeofday"), a.get("scene")
            if len(a) > (weather is not None) + (timeofday is not None) + (scene is not None):
                low = _lower_keys(a, _FRAME_KEYS)  # other keys, or these in another case
                weather, timeofday, scene = low.get("weather"), low.get("timeofday"), low.get("scene")
            i_weather(_text(weather))
            i_time(_text(timeofday))
            i_scene(_text(scene))
        else:
            i_weather(None)
            i_time(None)
            i_scene(None)

        labels = fr.labels
        if not labels:
            continue
        if name in seen:  # a repeated frame: the core rejects the image, its boxes go with it
            for j, lab in enumerate(labels):
                if lab is not _SKIP:
                    reject("object", source, f"{name}:{j}", "image_rejected", "repeated frame name", split)
            continue
        seen.add(name)

        start = n
        for j, lab in enumerate(labels):
            b = lab.box2d
            if b is None:
                if lab is _SKIP:
                    continue
                cat = lab.category
                d = no_box_detail.get(cat)
                if d is None:
                    d = no_box_detail[cat] = _json({"category": cat})
                reject("object", source, f"{name}:{j}", "no_box2d", d, split)
                continue
            cat = lab.category
            m = cats.get(cat)
            if m is None:
                m = cats[cat] = map_category(cat)
            category, ignored = m
            if category is None:
                col.notes[f"unknown_category:{cat}"] += 1
            occ = trunc = None
            crowd = False
            a = lab.attributes
            if a:
                occ, trunc = a.get("occluded"), a.get("truncated")
                if len(a) > (occ is not None) + (trunc is not None) + ("trafficLightColor" in a):
                    low = _lower_keys(a, _LABEL_KEYS)  # crowd / ignored, or keys in another case
                    occ, trunc = low.get("occluded"), low.get("truncated")
                    crowd = bool(as_bool(low.get("crowd")))
                    ignored = ignored or bool(as_bool(low.get("ignored")))
                if occ.__class__ is not bool and occ is not None:
                    occ = as_bool(occ)
                if trunc.__class__ is not bool and trunc is not None:
                    trunc = as_bool(trunc)
            if crowd or ignored:
                special.append((n, crowd, ignored))
            o_id(f"{name}:{j}")
            o_cat(category)
            o_x1(b.x1)
            o_y1(b.y1)
            o_x2(b.x2)
            o_y2(b.y2)
            o_occ(occ)
            o_trunc(trunc)
            n += 1
        o_img_many([name] * (n - start))

    n_frames = len(img["source_id"])
    img["source"].extend([source] * n_frames)
    img["file_name"].extend(img["source_id"])  # the frame name is the file name
    img["split"].extend([split] * n_frames)
    crowd_col, ignored_col = [False] * n, [False] * n
    for row, crowd, ignored in special:
        crowd_col[row], ignored_col[row] = crowd, ignored
    obj["iscrowd"].extend(crowd_col)
    obj["ignored"].extend(ignored_col)
    obj["source"].extend([source] * n)
    obj["corner_case"].extend([None] * n)


# ----------------------------------------------------------------------------------------------
# the generic path: only when the typed decode met a record of the wrong shape


def _validated_frames(col: Collector, data: Any, source: str, split: str) -> list[Frame]:
    """Check each raw frame and label on its own; bad ones are rejected with the reason and the
    decoder's message, the rest become typed frames for ``_collect``."""
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        data = data["frames"]
    if not isinstance(data, list):
        raise ConvertError(f"{source}: expected a list of frames, got {type(data).__name__}")
    frames: list[Frame] = []
    for i, raw in enumerate(data):
        if not isinstance(raw, dict):
            col.reject("image", source, f"frames[{i}]", "malformed_record", _json(raw), split)
            continue
        labels = raw.get("labels")
        key = raw.get("name") if isinstance(raw.get("name"), str) else f"frames[{i}]"
        try:
            fr = msgspec.convert({k: v for k, v in raw.items() if k != "labels"}, Frame)
        except msgspec.ValidationError as e:
            col.reject("image", source, key, "malformed_record", f"{e}: {_json(raw)}", split)
            for j, _ in enumerate(labels if isinstance(labels, list) else []):
                col.reject("object", source, f"{key}:{j}", "image_rejected", "frame is malformed", split)
            continue
        if labels is not None and not isinstance(labels, list):
            col.reject(
                "object", source, f"{key}:labels", "malformed_record", f"labels: {_json(labels)}", split
            )
            labels = None
        if labels is not None:
            typed: list[Label] = []
            for j, lab in enumerate(labels):
                try:
                    typed.append(msgspec.convert(lab, Label))
                except msgspec.ValidationError as e:
                    reason = "bad_box" if "$.box2d" in str(e) else "malformed_record"
                    col.reject("object", source, f"{key}:{j}", reason, f"{e}: {_json(lab)}", split)
                    typed.append(_SKIP)
            fr.labels = typed
        frames.append(fr)
    return frames


# ----------------------------------------------------------------------------------------------
# locating the files


def split_from_name(path: Path) -> str | None:
    m = _SPLIT_RE.search(path.stem.lower())
    return m.group(1) if m else None


def _find_labels(root: Path, split: str | None) -> Path:
    splits = [split] if split else ["train", "val", "test"]
    found = [
        p
        for s in splits
        for p in (
            root / "labels" / "det_20" / f"det_{s}.json",
            root / "labels" / f"bdd100k_labels_images_{s}.json",
        )
        if p.is_file()
    ]
    # det_20 before 2018 for the same split; without --split the file must be unambiguous
    if split and found:
        return found[0]
    if len(found) == 1:
        return found[0]
    if found:
        names = ", ".join(str(p.relative_to(root)) for p in found)
        raise ConvertError(f"{root}: several BDD100K label files ({names}): choose one with --split")
    want = f"det_{split}.json" if split else "det_<split>.json"
    raise ConvertError(
        f"{root}: no BDD100K labels (looked for labels/det_20/{want} and labels/bdd100k_labels_images_*.json)"
    )


def _image_folder(root: Path | None, images: Path | None, ann: Path, split: str) -> Path:
    if images is not None:
        return images
    if root is not None:
        return root / "images" / "100k" / split
    # labels/bdd100k_labels_images_<s>.json (2018) or labels/det_20/det_<s>.json (2020)
    for up in (ann.parent.parent, ann.parent.parent.parent):
        cand = up / "images" / "100k" / split
        if cand.is_dir():
            return cand
    return ann.parent


def _read_bytes(path: Path) -> bytes:
    return read_file_bytes(path)


def _image_size(image_size: Any) -> tuple[float, float] | None:
    if image_size is None:
        return None
    vals = [as_number(v) for v in image_size] if isinstance(image_size, list | tuple) else []
    if len(vals) != 2 or any(v is None or not v > 0 for v in vals):
        raise ConvertError(
            f"bdd100k: --image-size must be two positive numbers WIDTH HEIGHT, got {image_size!r}"
        )
    return vals[0], vals[1]  # type: ignore[return-value]


def read_bdd(
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None,
    split_by: str | None = None,
    options: ConvertOptions | None = None,
    image_size: Any = None,
    **_: Any,
) -> Collector:
    """``--ann`` one labels json (2018 or det_20), or ``--root R`` holding ``labels/det_20/det_<split>.json``
    or ``labels/bdd100k_labels_images_<split>.json``; images default to ``images/100k/<split>``."""
    size = _image_size(image_size)
    if ann is None:
        if root is None:
            raise ConvertError("bdd100k: give --root DIR or --ann FILE")
        ann = _find_labels(root, split)
    split = split or split_from_name(ann) or "all"
    col = Collector("bdd100k", _image_folder(root, images, ann, split))
    source = ann.name
    data = _read_bytes(ann)

    enabled = gc.isenabled()
    gc.disable()  # millions of fresh containers: collection passes would find nothing to free
    try:
        try:
            decoded = _DECODER.decode(data)
            frames = decoded.frames if isinstance(decoded, FrameSet) else decoded
        except msgspec.ValidationError:
            try:
                generic = msgspec.json.decode(data)
            except msgspec.DecodeError as e:  # pragma: no cover - the typed decode parsed it already
                raise ConvertError(f"{ann}: not valid json: {e}") from None
            del data
            frames = _validated_frames(col, generic, source, split)
            del generic
        except msgspec.DecodeError as e:
            # Python's json.dump writes NaN/Infinity, which strict parsers refuse: read such a file
            # generically (as load_json does for COCO files) so only those boxes are bad_box
            try:
                generic = json.loads(data)
            except (ValueError, RecursionError):
                raise ConvertError(f"{ann}: not valid json: {e}") from None
            del data
            frames = _validated_frames(col, generic, source, split)
            del generic
        else:
            del data, decoded  # only ``frames`` is needed now, and _collect frees it as it goes
        _collect(col, frames, source, split, size)
    finally:
        if enabled:
            gc.enable()
    return col
