"""Exchange formats other projects train and evaluate REC on: VLM-R1 JSONL and lmms-lab parquet.

Both carry one box per expression and no category, so every object gets the category ``object``.
Objects are deduplicated per (image, box to 0.01 px): two lines or rows about the same box share one
object (the core would otherwise reject the second as ``duplicate_box`` and lose its expression).

Splits: ``--split`` if given, else the split the file name names (``refcoco_testA.jsonl``,
``val-00000-of-00002.parquet``: a ``train``/``val``/``validation``/``test``/``testA``/``testB``
token), else ``all``. With ``--root`` (a folder of files) and ``--split``, only the files whose
name names that split are read (all of them if no file name names any split). An image used by
files of different splits gets the split ``mixed``; each expression keeps its own file's split.

vlmr1-jsonl (``--ann a.jsonl:b.json`` or ``--root`` folder of ``*.jsonl`` / ``*.json``; ``--images``,
default the first file's folder, is what the relative ``image`` paths are under). Two record shapes,
one per JSONL line or as one json array (a ``.json`` file: VLM-R1's released
``rec_jsons_processed/refcoco_val.json`` and the like). A VLM-R1 REC record is ``{"image",
"problem": "Please provide the bounding box coordinate of the region this sentence describes: X.",
"normal_caption": "X", "solution": [x1, y1, x2, y2] (or "<answer>[...]</answer>"), "width",
"height"}``: the expression is ``normal_caption`` (else cut out of ``problem``), the box
``solution`` in pixels, the size ``width``/``height`` when present (``normalized_solution`` is the
0-1000 copy and is not read). A conversation record is
``{"id", "image", "conversations": [{"from": "human", "value": "<image>..."}, {"from": "gpt",
"value": "[x1, y1, x2, y2]"}]}`` with the box in pixels of the original image. The answer may be
wrapped (``<answer>...</answer>``, ```` ```json ```` fences, ``{"bbox_2d": [...]}``); exactly one
4-number list must be in it. InternVL ``<box>[[...]]</box>`` and Qwen2-VL ``<|box_start|>`` answers
hold 0-1000 normalised coordinates, not pixels: they are rejected (``normalised_box``) rather than
misread. The expression is the human turn minus ``<image>`` tokens and the
instruction around it (``extract_expression``):
  1. the text of a ``<ref>...</ref>`` span, if there is one;
  2. else, trailing answer-format instructions are cut ("First output the thinking process in
     <think> ...", "Output the final answer in JSON format.");
  3. then the first matching wrapper gives the expression: "... describes: X" / any "...: X" whose
     lead-in mentions a box, region, coordinate or locating (LLaVA / VLM-R1: "Please provide the
     bounding box coordinate of the region this sentence describes: X."), "Locate / Find / Detect
     / Ground X [in the image]", "Output / Give / Provide the bounding box of X [in the image]",
     "Where is X?"; quotes and one final period of a wrapped expression are dropped;
  4. else the whole remaining text is the expression.
Bad records are rejected as expressions keyed ``line N`` (JSONL) or ``[i]`` (json array): ``invalid_json``,
``malformed_record`` (missing / mistyped keys), ``unparseable_box``, ``multiple_boxes``,
``normalised_box``, ``multi_image``.

lmms-parquet (``--ann file.parquet`` or ``--root`` folder, searched recursively): the lmms-lab
RefCOCO eval copies (``question_id, image{bytes,path}, question, answer: list[str], bbox`` xywh,
``iscrowd, file_name``). Each string of ``answer`` is one expression. The embedded image bytes are
written once per ``file_name`` (atomically, under a sanitised name that cannot leave the folder) to
``extra["workspace_images"]`` (the workspace's image folder), else to ``--images``. Rows are read
in batches so memory stays bounded. Unusable rows are rejected: ``missing_image_bytes``,
``unparseable_box``, ``malformed_record``, ``no_expression``; a non-string answer is
``malformed_expression``.
"""

from __future__ import annotations

import functools
import json
import os
import posixpath
import re
import tempfile
from pathlib import Path
from typing import Any

import msgspec

from curate.convert.coco import as_bool, as_id, as_number, load_json, split_from_name, xywh_to_xyxy
from curate.convert.core import Collector, ConvertError, stable_id

CATEGORY = "object"  # neither format names categories
MIXED = "mixed"

# ----------------------------------------------------------------------------------------------
# shared helpers


def _files_with_splits(
    files: list[Path], split: str | None, from_root: Path | None
) -> list[tuple[Path, str]]:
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


class _Targets:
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


# ----------------------------------------------------------------------------------------------
# VLM-R1 JSONL: the expression and the box out of a conversation

_IMAGE_TOKEN = re.compile(r"<image>", re.IGNORECASE)
_REF_SPAN = re.compile(r"<ref>(.*?)</ref>", re.IGNORECASE | re.DOTALL)
_TRAILERS = re.compile(
    r"(?:^|(?<=[.?!])\s+|\n)\s*(?:"
    r"first output the thinking process\b"
    r"|output the (?:final )?answer\b"
    r"|(?:please )?(?:answer|respond|reply) (?:in|with) (?:the )?(?:format|json|a bounding box|coordinates)\b"
    r"|output (?:its|the) (?:bbox|bounding box) coordinates?\b"
    r").*$",
    re.IGNORECASE | re.DOTALL,
)
_IN_IMAGE = r"(?:\s+(?:in|from) (?:the|this) (?:image|picture|photo|scene))?"
_WRAPPERS = [
    # "...the region this sentence describes: X." and any "<instruction about boxes>: X"
    re.compile(
        r"^[^:]*\b(?:describes?|described|refers? to|referring|bounding box|bbox|box|coordinates?|"
        r"region|locate|find|ground(?:ing)?|detect)\b[^:]*:\s*(?P<x>.+)$",
        re.IGNORECASE | re.DOTALL,
    ),
    re.compile(
        r"^(?:please\s+)?(?:locate|find|detect|ground|identify|point out|highlight)\s+(?P<x>.+?)"
        + _IN_IMAGE
        + r"\s*[.?!]?$",
        re.IGNORECASE | re.DOTALL,
    ),
    re.compile(
        r"^(?:please\s+)?(?:output|give|provide|return|predict)\s+(?:me\s+)?(?:the\s+)?"
        r"(?:bounding box|bbox|box)(?:\s+coordinates?)?\s+(?:of|for)\s+(?P<x>.+?)"
        + _IN_IMAGE
        + r"\s*[.?!]?$",
        re.IGNORECASE | re.DOTALL,
    ),
    re.compile(r"^where is\s+(?P<x>.+?)" + _IN_IMAGE + r"\s*\??$", re.IGNORECASE | re.DOTALL),
]
_QUOTES = "\"'“”‘’`"


def extract_expression(prompt: str) -> str:
    """The referring expression inside a REC instruction (rules in the module docstring)."""
    text = _IMAGE_TOKEN.sub(" ", prompt).strip()
    ref = _REF_SPAN.search(text)
    if ref:
        return ref.group(1).strip().strip(_QUOTES).strip()
    text = _TRAILERS.sub("", text).strip()
    for pattern in _WRAPPERS:
        m = pattern.match(text)
        if m:
            x = m.group("x").strip()
            if x.endswith("."):
                x = x[:-1]
            return x.strip().strip(_QUOTES).strip()
    return text


_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_BOX_RE = re.compile(rf"\[\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*\]")
# InternVL "<box>[[x1, y1, x2, y2]]</box>" and Qwen2-VL "<|box_start|>(x1,y1),(x2,y2)<|box_end|>"
# answers are in a 0-1000 normalised space, not pixels of the original image
_NORMALISED_BOX = re.compile(r"<box>|<\|box_start\|>", re.IGNORECASE)
_ANSWER_SPAN = re.compile(r"<answer>(.*?)</answer>", re.IGNORECASE | re.DOTALL)


def parse_box(value: Any) -> tuple[tuple[float, float, float, float] | None, str | None]:
    """(box, None) or (None, reason): one x1,y1,x2,y2 box out of an answer in any usual wrapping."""
    if isinstance(value, dict):
        inner = next((value[k] for k in ("bbox_2d", "bbox", "box") if k in value), None)
        return parse_box(inner) if inner is not None else (None, "unparseable_box")
    if isinstance(value, list | tuple):
        if len(value) == 1 and isinstance(value[0], list | tuple | dict):
            return parse_box(value[0])
        nums = [as_number(v) for v in value]
        if len(nums) == 4 and all(v is not None for v in nums):
            return (nums[0], nums[1], nums[2], nums[3]), None  # type: ignore[return-value]
        return None, "unparseable_box"
    if not isinstance(value, str):
        return None, "unparseable_box"
    if _NORMALISED_BOX.search(value):  # model-space coordinates, not pixels: never misread them
        return None, "normalised_box"
    span = _ANSWER_SPAN.search(value)
    text = span.group(1) if span else value
    boxes = list(dict.fromkeys(tuple(float(v) for v in m.groups()) for m in _BOX_RE.finditer(text)))
    if not boxes:
        return None, "unparseable_box"
    if len(boxes) > 1:
        return None, "multiple_boxes"
    return boxes[0], None  # type: ignore[return-value]


def _turns(conversations: Any) -> tuple[str | None, Any]:
    """(first human turn's text, the first assistant answer after it)."""
    human, answer = None, None
    if not isinstance(conversations, list):
        return None, None
    for turn in conversations:
        if not isinstance(turn, dict):
            continue
        who = str(turn.get("from", turn.get("role", ""))).lower()
        value = turn.get("value", turn.get("content"))
        if human is None and who in ("human", "user"):
            human = value if isinstance(value, str) else None
        elif human is not None and who in ("gpt", "assistant", "model"):
            answer = value
            break
    return human, answer


def _jsonl_files(root: Path | None, ann: Path | None) -> list[Path]:
    if ann is not None:
        files = [Path(p) for p in str(ann).split(":") if p]
        if not files:
            raise ConvertError("vlmr1-jsonl: --ann names no file")
    else:
        assert root is not None
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in (".jsonl", ".json") and p.is_file())
        if not files:
            raise ConvertError(f"{root}: no *.jsonl or *.json files in the folder")
    for f in files:
        if f.is_dir():
            raise ConvertError(f"{f}: is a directory, expected a jsonl file")
        if not f.is_file():
            raise ConvertError(f"{f}: file not found")
    return files


def _records(path: Path, col: Collector, decoder: msgspec.json.Decoder):
    """(key, record or None, raw text, why-not) for each record of one file: JSONL lines, or one
    json array (VLM-R1's released ``rec_jsons_processed/*.json``)."""
    try:
        fh = path.open("rb")
    except OSError as e:
        raise ConvertError(f"{path}: cannot read: {e.strerror or e}") from None
    with fh:
        head = fh.read(4096).lstrip().removeprefix(b"\xef\xbb\xbf").lstrip()
        fh.seek(0)
        if path.suffix.lower() == ".json" or head.startswith(b"["):
            data = load_json(path)
            if isinstance(data, dict):  # {"data": [...]} / {"annotations": [...]} wrappers
                data = next(
                    (v for k, v in data.items() if k in ("data", "annotations") and isinstance(v, list)), data
                )
            if not isinstance(data, list):
                raise ConvertError(f"{path}: expected a json array of REC records, got {type(data).__name__}")
            for i, rec in enumerate(data):
                yield f"[{i}]", rec, None, None
            return
        for n, raw in enumerate(fh, 1):
            if not raw.strip():
                col.notes["blank jsonl lines"] += 1
                continue
            try:
                yield f"line {n}", decoder.decode(raw), raw, None
            except msgspec.DecodeError as e:
                yield f"line {n}", None, raw, f"not valid json ({e})"


def _reject_record(
    col: Collector, source: str, split: str, key: str, reason: str, why: str, raw: Any
) -> None:
    text = raw.decode("utf-8", errors="replace").rstrip("\n") if isinstance(raw, bytes) else _json(raw)
    col.reject("expression", source, key, reason, f"{why}: {text[:500]}", split)


def _image_of(rec: dict) -> tuple[str | None, str | None, str]:
    """(image path, None) or (None, reason, why) of one record."""
    image = rec.get("image")
    if isinstance(image, list):
        if len(image) != 1:
            return None, "multi_image", f"{len(image)} images; REC needs one"
        image = image[0]
    if not isinstance(image, str) or not image.strip():
        return None, "malformed_record", "no 'image' path"
    return posixpath.normpath(image.strip()), None, ""  # "./a.jpg" and "a.jpg" are one image


def _expression_and_box(rec: dict) -> tuple[str | None, Any, str | None, str]:
    """(expression, box, None, "") or (None, None, reason, why): a ``conversations`` record, or a
    VLM-R1 REC record (``problem`` / ``solution``, the expression in ``normal_caption``)."""
    if "conversations" in rec:
        human, answer = _turns(rec.get("conversations"))
        if human is None or answer is None:
            return None, None, "malformed_record", "'conversations' lacks a human turn followed by an answer"
        text, answer_of = extract_expression(human), answer
    elif "problem" in rec or "solution" in rec:
        caption, problem = rec.get("normal_caption"), rec.get("problem")
        if isinstance(caption, str) and caption.strip():
            text = caption.strip()
        elif isinstance(problem, str):
            text = extract_expression(problem)
        else:
            return None, None, "malformed_record", "neither 'normal_caption' nor a 'problem' text"
        if "solution" not in rec:
            return None, None, "malformed_record", "no 'solution' box"
        answer_of = rec["solution"]
    else:
        return None, None, "malformed_record", "neither 'conversations' nor 'problem'/'solution'"
    box, problem = parse_box(answer_of)
    if box is None:
        return None, None, problem or "unparseable_box", "no single [x1, y1, x2, y2] box in the answer"
    return text, box, None, ""


def read_vlmr1(
    root: Path | None, images: Path | None, split: str | None, ann: Path | None = None, **_: Any
) -> Collector:
    files = _files_with_splits(_jsonl_files(root, ann), split, root if ann is None else None)
    col = Collector("vlmr1-jsonl", images or files[0][0].parent)
    targets = _Targets(col)
    image_source: dict[str, str] = {}
    decoder = msgspec.json.Decoder()
    for path, fsplit in files:
        source = path.name
        reject = functools.partial(_reject_record, col, source, fsplit)
        records = 0
        for key, rec, raw, bad_json in _records(path, col, decoder):
            records += 1
            shown = raw if raw is not None else rec
            if bad_json is not None:
                reject(key, "invalid_json", bad_json, shown)
                continue
            if not isinstance(rec, dict):
                reject(key, "malformed_record", "record is not a json object", shown)
                continue
            image, reason, why = _image_of(rec)
            if image is None:
                reject(key, reason, why, shown)
                continue
            text, box, reason, why = _expression_and_box(rec)
            if text is None:
                reject(key, reason, why, shown)
                continue
            image_source.setdefault(image, source)
            w, h = as_number(rec.get("width")), as_number(rec.get("height"))
            if w is not None and h is not None:
                targets.sizes.setdefault(image, (w, h))
            obj = targets.object_for(image, box, fsplit, source)
            rid = as_id(rec.get("id"))
            col.add_expr(
                source=source,
                source_id=f"{source}:{rid if rid is not None else key}",
                image_source_id=image,
                object_source_id=obj,
                text=text,
                split=fsplit,
            )
        if not records:  # as for an empty json file: most likely a failed download or copy
            raise ConvertError(f"{path}: empty file (no records)")
    targets.emit_images(image_source)
    return col


# ----------------------------------------------------------------------------------------------
# lmms-lab parquet

_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]")
LMMS_COLUMNS = ("question_id", "image", "answer", "bbox", "iscrowd", "file_name")
LMMS_REQUIRED = ("image", "answer", "bbox")


def safe_image_name(name: str) -> str:
    """A plain file name for ``name`` that cannot leave its folder; names that had to change get a
    hash of the original so two different sources never share a file."""
    base = re.split(r"[\\/]", name)[-1]
    clean = _UNSAFE_CHARS.sub("_", base).lstrip(".")[:150]
    if clean != name or not clean:
        stem, ext = os.path.splitext(clean)
        clean = f"{stem or 'image'}-{stable_id(name)[:10]}{ext if len(ext) <= 8 else ''}"
    return clean


def write_atomic(folder: Path, name: str, data: bytes) -> None:
    """Write ``folder/name`` via a temp file + rename; an identical file already there is kept."""
    dest = folder / name
    try:
        if dest.is_file() and not dest.is_symlink() and dest.stat().st_size == len(data):
            if dest.read_bytes() == data:
                return
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, dest)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as e:
        raise ConvertError(f"{dest}: cannot write extracted image: {e.strerror or e}") from None


def _parquet_files(root: Path | None, ann: Path | None) -> list[Path]:
    if ann is not None:
        if ann.is_dir():
            raise ConvertError(f"{ann}: is a directory, expected a parquet file (or pass it as --root)")
        if not ann.is_file():
            raise ConvertError(f"{ann}: file not found")
        return [ann]
    assert root is not None
    files = sorted(p for p in root.rglob("*.parquet") if p.is_file())
    if not files:
        raise ConvertError(f"{root}: no *.parquet files under the folder")
    return files


def _image_folder(images: Path | None, extra: dict[str, Any]) -> Path:
    folder = extra.get("workspace_images") or images
    if folder is None:
        raise ConvertError(
            "lmms-parquet: the images are embedded in the parquet; give --images DIR to extract them into"
        )
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConvertError(f"{folder}: cannot create the image folder: {e.strerror or e}") from None
    return folder


def _iter_rows(path: Path, batch_size: int = 64):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
        names = pf.schema_arrow.names
        missing = [c for c in LMMS_REQUIRED if c not in names]
        if missing:
            raise ConvertError(f"{path}: not an lmms-lab REC parquet: no column(s) {', '.join(missing)}")
        cols = [c for c in LMMS_COLUMNS if c in names]
        for batch in pf.iter_batches(batch_size=batch_size, columns=cols):
            yield from batch.to_pylist()
    except (pa.ArrowException, OSError) as e:
        raise ConvertError(f"{path}: not a readable parquet file: {str(e).splitlines()[0]}") from None


def _reject_row(col: Collector, source: str, key: str, row: dict, split: str, reason: str, why: str) -> None:
    col.reject("expression", source, key, reason, f"{why}: {_json(_row_detail(row))}", split)


def _row_detail(row: dict) -> dict:
    """The row minus its image bytes (a reject keeps the record, not a megabyte of JPEG)."""
    img = row.get("image")
    shown = {k: v for k, v in row.items() if k != "image"}
    if isinstance(img, dict):
        b = img.get("bytes")
        shown["image"] = {"path": img.get("path"), "bytes": None if b is None else f"<{len(b)} bytes>"}
    return shown


def read_lmms(
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None = None,
    **extra: Any,
) -> Collector:
    files = _files_with_splits(_parquet_files(root, ann), split, root if ann is None else None)
    folder = _image_folder(images, extra)
    col = Collector("lmms-parquet", folder)
    targets = _Targets(col)
    image_source: dict[str, str] = {}
    written: dict[str, str] = {}  # safe file name -> image key it holds (collision guard)
    for path, fsplit in files:
        source = path.name
        for i, row in enumerate(_iter_rows(path)):
            qid = as_id(row.get("question_id"))
            key = qid or f"row {i}"

            reject = functools.partial(_reject_row, col, source, key, row, fsplit)
            img = row.get("image")
            data = img.get("bytes") if isinstance(img, dict) else img
            if not isinstance(data, bytes) or not data:
                reject("missing_image_bytes", "the row embeds no image bytes")
                continue
            name = next(
                (
                    v.strip()
                    for v in (row.get("file_name"), img.get("path") if isinstance(img, dict) else None)
                    if isinstance(v, str) and v.strip()
                ),
                None,
            )
            image = name or f"sha1-{stable_id(data)}"
            box = xywh_to_xyxy(row.get("bbox"))
            if box is None:
                reject("unparseable_box", "bbox is not 4 numbers (x, y, w, h)")
                continue
            answers = row.get("answer")
            if isinstance(answers, str):
                answers = [answers]
            if not isinstance(answers, list):
                reject("malformed_record", "answer is not a list of expressions")
                continue
            if not answers:
                reject("no_expression", "answer holds no expression")
                continue
            if image not in image_source:
                fname = safe_image_name(image)
                if written.get(fname, image) != image:  # two sources, one sanitised name
                    fname = safe_image_name(f"{image}\x00{len(written)}")
                write_atomic(folder, fname, data)
                written[fname] = image
                targets.image_files[image] = fname
                image_source[image] = source
            obj = targets.object_for(image, box, fsplit, source, iscrowd=bool(as_bool(row.get("iscrowd"))))
            for k, text in enumerate(answers):
                sid = f"{key}#{k}" if qid else f"{source}:{key}#{k}"
                if not isinstance(text, str):
                    col.reject("expression", source, sid, "malformed_expression", _json(text), fsplit)
                    continue
                col.add_expr(
                    source=source,
                    source_id=sid,
                    image_source_id=image,
                    object_source_id=obj,
                    text=text,
                    split=fsplit,
                )
    targets.emit_images(image_source)
    return col


def _json(v: Any) -> str:
    return json.dumps(v, ensure_ascii=False, default=repr)[:1500]
