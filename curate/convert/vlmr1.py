"""VLM-R1 JSONL (``vlmr1-jsonl``): the expression and the box out of a conversation or a REC record.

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
"""

from __future__ import annotations

import functools
import posixpath
import re
from pathlib import Path
from typing import Any

import msgspec

from curate.convert.coco import as_id, as_number, load_json
from curate.convert.core import Collector, ConvertError
from curate.convert.exchange import Targets, files_with_splits, record_json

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
    text = raw.decode("utf-8", errors="replace").rstrip("\n") if isinstance(raw, bytes) else record_json(raw)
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
    files = files_with_splits(_jsonl_files(root, ann), split, root if ann is None else None)
    col = Collector("vlmr1-jsonl", images or files[0][0].parent)
    targets = Targets(col)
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
