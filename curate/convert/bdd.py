"""BDD100K detection labels: the 2018 ``bdd100k_labels_images_<split>.json``, the 2020 det_20
(Scalabel) ``det_<split>.json`` and the box-tracking ``box_track_20/<split>/`` folder of per-video
files. Each file is a list of frames (Scalabel may wrap it as ``{"frames": [...], "config": ...}``)::

    {name, url, videoName, attributes: {weather, scene, timeofday}, size, labels: [{id, category, attributes, box2d}]}

Decisions (formats.md):

- Boxes: ``box2d`` x1,y1,x2,y2 float pixels is kept as is, read with an *exclusive* right/bottom
  edge like the rest of the project: area = (x2 - x1) * (y2 - y1), no +1 (Scalabel's COCO export
  adds 1; the older BDD converter does not). A zero-width box (x1 == x2) is ``degenerate_box``.
- Categories: the 10 det_20 classes; legacy names bike, motor, person, van, caravan are mapped;
  ``other person`` / ``other vehicle`` / ``trailer`` become pedestrian / car / truck with
  ``ignored=True``. The categories a Scalabel file declares in ``config.categories`` (KITTI's
  ``cyclist``; nested ``subcategories`` included) are known under their own names. Any other
  category with a box becomes null (the core rejects it as ``unknown_category``, the name kept).
- Labels without ``box2d`` (lane, drivable area) are rejected ``no_box2d`` so they are counted;
  a frame without ``labels`` is an image with no objects.
- Attribute keys (label ``occluded``/``truncated``/``crowd``/``ignored``, frame
  ``weather``/``scene``/``timeofday``) are matched case-insensitively (``Occluded`` is seen in
  user files).
- Ids: BDD's own label ids are not promised to be unique across frames (int in 2018, str in
  det_20), so an object is ``<frame name>:<label index>``. Objects of a repeated frame name are rejected ``image_rejected``
  (the core rejects the repeated image as ``duplicate_id``).
- Sizes: a frame's ``size``, else Scalabel's ``config.imageSize`` (one size for the whole file),
  else ``--image-size``; without any the core reads the image header.
- Image files: a relative ``url`` (Scalabel's image location, e.g. KITTI's
  ``detection/training/image_2/000000.png``) wins over ``name``; a ``name`` that is a web URL
  gives its last path part; a frame with a ``videoName`` (``video_name`` in older per-video files)
  is ``<videoName>/<name>``, the layout of ``images/track/<split>/`` and of BDD100K's COCO export,
  except a 100k image named after its video (``<videoName>.jpg``) and a frame whose ``<name>``
  alone exists under a checked image folder. The image's source id is that file name.
- Finding the labels under ``--root``: ``labels/det_20/det_<split>.json``,
  ``labels/bdd100k_labels_images_<split>.json`` or ``labels/box_track_20/<split>/``. ``--format
  det_20|2018|box_track_20`` picks one; without it a single split with several releases reads
  det_20, then 2018, and says so (the chosen file is always named in ``messages``). Files of
  several splits need ``--split``.
- Labels that carry a ``score`` are predictions rather than ground truth: they convert, counted in
  ``notes``.

Speed: a det file holds 1.2M boxes, so the file is decoded straight into typed msgspec Structs and
the columns are filled in one tight loop. Only if the typed decode finds a record of the wrong
shape is the file decoded generically and validated record by record, rejecting bad ones.

Over 500 lines because one reader takes all three BDD100K label releases (2018, det_20,
box_track_20), their file layouts and their quirks above, through one frame model.
"""

from __future__ import annotations

import gc
import json
import re
from pathlib import Path
from typing import Any

import msgspec

from curate.convert.coco import as_bool, as_number, normalise_category, read_file_bytes, split_from_folder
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
_WEB_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
FORMATS = ("det_20", "2018", "box_track_20")  # --format, in the order preferred without it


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
    score: Any = None  # predictions carry one


class Size(msgspec.Struct, gc=False):
    width: float
    height: float


class Frame(msgspec.Struct):
    name: str
    attributes: dict[str, Any] | None = None
    labels: list[Label] | None = None
    size: Size | None = None
    url: Any = None  # str: where the image is (relative path or web URL)
    videoName: Any = None  # str: the tracking sequence, the image's sub-folder
    video_name: Any = None  # the same in BDD100K's older per-video tracking files


class Config(msgspec.Struct):
    imageSize: Size | None = None
    categories: Any = None  # [{name, subcategories}]: read leniently (declared_categories)


class FrameSet(msgspec.Struct):  # Scalabel's dataset wrapper {"frames": [...], "config": ...}
    frames: list[Frame]
    config: Config | None = None


_DECODER = msgspec.json.Decoder(list[Frame] | FrameSet)


# ----------------------------------------------------------------------------------------------
# categories and attributes


def map_category(raw: Any, declared: frozenset[str] = frozenset()) -> tuple[str | None, bool]:
    """(category or None, ignored) for a BDD category name of either release: a det_20 class, else
    a category the file declares."""
    name = normalise_category(raw)
    if name is None:
        return None, False
    if name in IGNORED_CLASSES:
        return IGNORED_CLASSES[name], True
    det = LEGACY_NAMES.get(name, name)
    if det in DET_CLASSES:
        return det, False
    return (name, False) if name in declared else (None, False)


def declared_categories(config: Config | None) -> frozenset[str]:
    """Every category name of Scalabel's ``config.categories`` tree (anything else in it is skipped)."""
    names: set[str] = set()
    todo = [config.categories] if config is not None else []
    while todo:
        node = todo.pop()
        if isinstance(node, list):
            todo.extend(node)
        elif isinstance(node, dict):
            if (name := normalise_category(node.get("name"))) is not None:
                names.add(name)
            todo.append(node.get("subcategories"))
    return frozenset(names)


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


def file_name_of(fr: Frame) -> str:
    """The image file of a frame, relative to the image folder (rules in the module docstring)."""
    url, name = fr.url, fr.name
    video = fr.videoName if fr.videoName is not None else fr.video_name
    if isinstance(url, str) and url.strip() and not _WEB_URL.match(url.strip()):
        return url.strip()
    if _WEB_URL.match(name):
        return name.split("?", 1)[0].rstrip("/").rsplit("/", 1)[-1] or name
    if isinstance(video, str) and video.strip() and "/" not in name:
        video = video.strip()
        if name.rsplit(".", 1)[0] != video:  # a 100k image is named after its video: no folder
            return f"{video}/{name}"
    return name


class _Files:
    """What the files of one conversion share: frame names seen, and where the images are."""

    def __init__(self, image_root: Path, check: bool):
        self.seen: set[str] = set()
        self.check = check and image_root.is_dir()  # only a real folder can say which file exists
        self.root = image_root
        self.flat_fallbacks = 0

    def name(self, fr: Frame) -> str:
        fname = file_name_of(fr)
        if self.check and fname != fr.name and "/" not in fr.name and fr.url is None:
            # a videoName frame whose image sits directly in the folder (det-style layouts)
            if not (self.root / fname).is_file() and (self.root / fr.name).is_file():
                self.flat_fallbacks += 1
                return fr.name
        return fname


def _collect(
    col: Collector,
    frames: list[Frame],
    source: str,
    split: str,
    image_size: tuple[float, float] | None,
    files: _Files,
    declared: frozenset[str] = frozenset(),
) -> None:
    """Append every frame and box to ``col`` (one pass; columns that are constant or nearly so are
    filled in bulk afterwards)."""
    img, obj = col.images, col.objects
    i_start = len(img["source_id"])
    i_id, i_w, i_h = img["source_id"].append, img["width"].append, img["height"].append
    i_weather, i_time, i_scene = img["weather"].append, img["timeofday"].append, img["scene"].append
    o_id, o_cat, o_img_many = obj["source_id"].append, obj["category"].append, obj["image_source_id"].extend
    o_src = obj["source_category"].append
    o_x1, o_y1, o_x2, o_y2 = obj["x1"].append, obj["y1"].append, obj["x2"].append, obj["y2"].append
    o_occ, o_trunc = obj["occluded"].append, obj["truncated"].append
    reject = col.reject
    cats: dict[Any, tuple[str | None, bool]] = {}
    no_box_detail: dict[Any, str] = {}
    special: list[tuple[int, bool, bool]] = []  # (row, iscrowd, ignored): rare, set after the loop
    seen = files.seen
    W, H = image_size if image_size else (None, None)
    n = 0  # object rows so far (of this file)
    scored = 0

    for k in range(len(frames)):
        fr = frames[k]
        frames[k] = None  # type: ignore[call-overload]  # free each frame once read: lower peak memory
        name = fr.name
        if fr.url is not None or fr.videoName is not None or fr.video_name is not None or "://" in name:
            name = files.name(fr)
        i_id(name)
        size = fr.size
        i_w(size.width if size is not None else W)
        i_h(size.height if size is not None else H)
        weather, timeofday, scene = _frame_conditions(fr.attributes)
        i_weather(weather)
        i_time(timeofday)
        i_scene(scene)

        labels = fr.labels
        if not labels:
            continue
        if name in seen:  # a repeated frame: the core rejects the image, its boxes go with it
            _reject_labels(reject, source, name, labels, split)
            continue
        seen.add(name)

        start = n
        for j, lab in enumerate(labels):
            b, cat = lab.box2d, lab.category
            if b is None:
                if lab is _SKIP:
                    continue
                d = no_box_detail.get(cat)
                if d is None:
                    d = no_box_detail[cat] = _json({"category": cat})
                reject("object", source, f"{name}:{j}", "no_box2d", d, split)
                continue
            m = cats.get(cat)
            if m is None:
                m = cats[cat] = map_category(cat, declared)
            category, ignored = m
            if lab.score is not None:
                scored += 1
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
            o_src(cat)
            o_x1(b.x1)
            o_y1(b.y1)
            o_x2(b.x2)
            o_y2(b.y2)
            o_occ(occ)
            o_trunc(trunc)
            n += 1
        o_img_many([name] * (n - start))

    _fill_constant_columns(col, source, split, i_start, n, special)
    if scored:
        col.notes["labels with a score (predictions, not ground truth?)"] += scored


def _reject_labels(reject, source: str, name: str, labels, split: str) -> None:
    """The boxes of a repeated frame, rejected with it."""
    for j, lab in enumerate(labels):
        if lab is not _SKIP:
            reject("object", source, f"{name}:{j}", "image_rejected", "repeated frame name", split)


def _frame_conditions(a: dict | None) -> tuple[str | None, str | None, str | None]:
    """A frame's weather, time of day and scene (keys in any case; other keys ignored)."""
    if not a:
        return None, None, None
    weather, timeofday, scene = a.get("weather"), a.get("timeofday"), a.get("scene")
    if len(a) > (weather is not None) + (timeofday is not None) + (scene is not None):
        low = _lower_keys(a, _FRAME_KEYS)  # other keys, or these in another case
        weather, timeofday, scene = low.get("weather"), low.get("timeofday"), low.get("scene")
    return _text(weather), _text(timeofday), _text(scene)


def _fill_constant_columns(
    col: Collector, source: str, split: str, i_start: int, n: int, special: list[tuple[int, bool, bool]]
) -> None:
    """The columns ``_collect`` leaves out of its loop, filled in bulk for this file's frames (from
    ``i_start``) and its ``n`` boxes (crowd / ignored from ``special``: rare)."""
    img, obj = col.images, col.objects
    n_frames = len(img["source_id"]) - i_start
    img["source"].extend([source] * n_frames)
    img["file_name"].extend(img["source_id"][i_start:])  # the source id is the file name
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


def _config(data: dict) -> Config | None:
    config = data.get("config")
    if not isinstance(config, dict):
        return None
    try:
        return msgspec.convert(config, Config)
    except msgspec.ValidationError:  # a config.imageSize that is not {width, height}: frames need their own
        return Config(categories=config.get("categories"))


def _validated_frames(
    col: Collector, data: Any, source: str, split: str
) -> tuple[list[Frame], Config | None]:
    """Check each raw frame and label on its own; bad ones are rejected with the reason and the
    decoder's message, the rest become typed frames for ``_collect``. Also returns the file's
    ``config``."""
    config = None
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        data, config = data["frames"], _config(data)
    if isinstance(data, dict) and "name" in data:
        raise ConvertError(
            f'{source}: expected a list of frames (or {{"frames": [...]}}), got one bare frame '
            f"{str(data.get('name'))[:80]!r}: put it in a list (Scalabel's loader refuses it too)"
        )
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
    return frames, config


# ----------------------------------------------------------------------------------------------
# locating the files


def split_from_name(path: Path) -> str | None:
    m = _SPLIT_RE.search(path.stem.lower())
    return m.group(1) if m else None


def _track_folder(path: Path) -> bool:
    return path.is_dir() and any(p.suffix.lower() == ".json" for p in path.iterdir())


def _candidates(root: Path, split: str) -> list[tuple[str, Path]]:
    labels = root / "labels"
    paths = (
        ("det_20", labels / "det_20" / f"det_{split}.json"),
        ("2018", labels / f"bdd100k_labels_images_{split}.json"),
        ("box_track_20", labels / "box_track_20" / split),
    )
    return [(f, p) for f, p in paths if (p.is_file() if f != "box_track_20" else _track_folder(p))]


def find_labels(root: Path, split: str | None, fmt: str | None) -> tuple[Path, str, str, str | None]:
    """(labels file or folder, its format, its split, a line naming the others) under ``--root``."""
    if fmt is not None and fmt not in FORMATS:
        raise ConvertError(f"bdd100k: --format {fmt!r}: choose one of {', '.join(FORMATS)}")
    found = [
        (s, f, p)
        for s in ([split] if split else ["train", "val", "test"])
        for f, p in _candidates(root, s)
        if fmt is None or f == fmt
    ]
    rel = lambda p: p.relative_to(root).as_posix() + ("/" if p.is_dir() else "")  # noqa: E731
    if not found:
        want = f"{fmt} labels" if fmt else "BDD100K labels"
        where = f" for split {split}" if split else ""
        raise ConvertError(
            f"{root}: no {want}{where} (looked for labels/det_20/det_<split>.json, "
            "labels/bdd100k_labels_images_<split>.json and labels/box_track_20/<split>/)"
        )
    splits = sorted({s for s, _, _ in found})
    if len(splits) > 1:
        names = ", ".join(rel(p) for _, _, p in found)
        raise ConvertError(f"{root}: BDD100K labels of several splits ({names}): choose one with --split")
    s, f, p = found[0]  # FORMATS order: det_20, then 2018, then box_track_20
    others = [f"{rel(q)} ({g})" for _, g, q in found[1:]]
    also = f"also there: {', '.join(others)}; --format {found[1][1]} reads it instead" if others else None
    return p, f, s, also


def _label_files(ann: Path) -> list[Path]:
    """``--ann``: one labels json, or a folder of them (Scalabel's per-video files, box_track_20)."""
    if ann.is_dir():
        files = sorted(p for p in ann.iterdir() if p.suffix.lower() == ".json" and p.is_file())
        if not files:
            raise ConvertError(f"{ann}: is a directory holding no .json label files")
        return files
    return [ann]


def _image_folder(root: Path | None, images: Path | None, ann: Path, split: str, fmt: str | None) -> Path:
    if images is not None:
        return images
    kinds = ("track", "100k") if fmt == "box_track_20" else ("100k", "track")
    if root is not None:
        for kind in kinds:
            if (root / "images" / kind / split).is_dir():
                return root / "images" / kind / split
        return root / "images" / kinds[0] / split
    # labels/bdd100k_labels_images_<s>.json, labels/det_20/det_<s>.json, labels/box_track_20/<s>/[v.json]
    for up in list(ann.resolve().parents)[:4]:
        for kind in kinds:
            cand = up / "images" / kind / split
            if cand.is_dir():
                return cand
    return ann if ann.is_dir() else ann.parent


def _image_size(image_size: Any) -> tuple[float, float] | None:
    if image_size is None:
        return None
    vals = [as_number(v) for v in image_size] if isinstance(image_size, list | tuple) else []
    if len(vals) != 2 or any(v is None or not v > 0 for v in vals):
        raise ConvertError(
            f"bdd100k: --image-size must be two positive numbers WIDTH HEIGHT, got {image_size!r}"
        )
    return vals[0], vals[1]  # type: ignore[return-value]


def _frames(col: Collector, path: Path, source: str, split: str) -> tuple[list[Frame], Config | None]:
    """The frames of one labels file, typed (the fast path) or validated one by one."""
    data = read_file_bytes(path)
    try:
        decoded = _DECODER.decode(data)
    except msgspec.ValidationError:
        try:
            generic = msgspec.json.decode(data)
        except msgspec.DecodeError as e:  # pragma: no cover - the typed decode parsed it already
            raise ConvertError(f"{path}: not valid json: {e}") from None
        del data
        return _validated_frames(col, generic, source, split)
    except msgspec.DecodeError as e:
        # Python's json.dump writes NaN/Infinity, which strict parsers refuse: read such a file
        # generically (as load_json does for COCO files) so only those boxes are bad_box
        try:
            generic = json.loads(data)
        except (ValueError, RecursionError):
            raise ConvertError(f"{path}: not valid json: {e}") from None
        del data
        return _validated_frames(col, generic, source, split)
    if isinstance(decoded, FrameSet):
        return decoded.frames, decoded.config
    return decoded, None


def read_bdd(
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None,
    split_by: str | None = None,
    options: ConvertOptions | None = None,
    image_size: Any = None,
    label_format: str | None = None,
    **_: Any,
) -> Collector:
    """``--ann`` one labels json (2018 or det_20) or a folder of per-video files (box_track_20), or
    ``--root R`` holding ``labels/det_20/det_<split>.json``, ``labels/bdd100k_labels_images_<split>.json``
    or ``labels/box_track_20/<split>/``; images default to ``images/100k/<split>`` (tracking:
    ``images/track/<split>``)."""
    size = _image_size(image_size)
    also = None
    if ann is None:
        if root is None:
            raise ConvertError("bdd100k: give --root DIR or --ann FILE")
        ann, label_format, split, also = find_labels(root, split, label_format)
    elif label_format is not None:
        raise ConvertError(f"{ann}: --format picks the labels under --root; with --ann that file is read")
    files = _label_files(ann)
    named = split_from_folder(ann) if ann.is_dir() else split_from_name(ann) or split_from_folder(ann.parent)
    split = split or named or "all"
    col = Collector("bdd100k", _image_folder(root, images, ann, split, label_format))
    shared = _Files(col.image_root, options is None or options.check_images)
    what = f" ({label_format})" if label_format else ""
    n = f"{len(files)} files in " if ann.is_dir() else ""
    col.messages.append(f"read {n}{ann}{what} as split {split}")
    if also:
        col.messages.append(also)

    enabled = gc.isenabled()
    gc.disable()  # millions of fresh containers: collection passes would find nothing to free
    try:
        for path in files:
            source = path.name if not ann.is_dir() else f"{ann.name}/{path.name}"
            frames, config = _frames(col, path, source, split)
            config_size = config.imageSize if config else None
            file_size = (config_size.width, config_size.height) if config_size else size
            _collect(col, frames, source, split, file_size, shared, declared_categories(config))
    finally:
        if enabled:
            gc.enable()
    if shared.flat_fallbacks:
        col.notes["frames with a videoName found directly in the image folder"] += shared.flat_fallbacks
    return col
