"""Answer parsing, IoU and rewards: defined once, shared by scoring, GRPO training and evaluation.

Pipeline of one rollout (``score_answer``, the one function `curate score`, `train eval` and
`train run` call on a backend's raw completion): ``parse_answer`` (text -> boxes in the model's own
coordinate space) -> ``to_pixels`` (the model adapter's conversion to original-image pixels) ->
``sanitize`` -> ``match_iou`` against the ground truth -> ``alpha * IoU + beta * format``
(VLM-R1's defaults, alpha = beta = 1), and ``label_agrees`` for the answer's labels. Nothing here
raises on bad model output; a bad answer is ``ok=False`` with a short ``reason`` and reward ``0``.

Accepted answer grammar (``parse_answer``)
-------------------------------------------
1. Region. Tags are matched as written (lowercase). Everything up to the last ``</think>`` is
   dropped; a ``<think>`` that never closes means the answer was cut off while thinking (reason
   ``truncated``). If an ``<answer>`` tag is present only its content is read (up to
   ``</answer>`` or the end of the text). Tags are searched in the first ``MAX_TEXT_CHARS``
   characters and the region read is capped at ``MAX_ANSWER_CHARS`` (4,000); text beyond it is
   treated as cut off there.
2. InternVL boxes. If the region holds ``<box>``, only box tags are read. Each tag's content holds
   one or more ``[x1, y1, x2, y2]`` groups (``<box>[[a,b,c,d], [e,f,g,h]]</box>``) or Qwen-VL
   point pairs ``(x1,y1),(x2,y2)``; every box of a tag gets the label of the ``<ref>...</ref>``
   written since the previous box tag (else ``None``). A box tag left open at the end of the text
   yields its complete groups.
3. JSON. Otherwise the region is read left to right; at each ``[`` or ``{`` one JSON value is
   decoded (code fences and prose around it are simply skipped). A flat list of numbers is one
   box; a dict with a ``bbox_2d`` / ``bbox`` / ``box`` / ``box_2d`` key is one box (or several if
   that value is a list of boxes), labelled by its ``label`` (or ``category``) string; other lists
   and dict values are searched recursively (lists of boxes, lists of dicts, ``{"boxes": ...}``).
   Boxes of every JSON value in the region are concatenated, so ``Box 1: [..], Box 2: [..]`` gives
   two boxes.
4. Fallback. Where a bracketed value is not JSON (``inf``, ``nan``, Python quotes, placeholders)
   or is cut off before it closes, its innermost ``[...]`` groups are read: a comma-separated
   list of plain numbers is a box attempt (label ``None``), a group with no digits is prose and
   skipped, a group with digits that is not a number list (``[5, 6, x, 8]``) is ``malformed``.
   A cut-off group (no closing bracket) is never a box: ``[1, 2, 3, 4`` may have been ``45``.
   A list cut off before its end first keeps its complete elements as JSON (so
   ``[{"bbox_2d": [..], "label": "car"}, {"bbox_2d": [5, 6`` keeps ``car``).

Every box attempt must have exactly four values (else ``bad_arity``), all finite (else ``nan``,
which covers ``inf`` and numbers too large for a float) and x2 > x1, y2 > y1 (else ``reversed``).
One bad box fails the whole answer (the model must learn the format); the reason is the first
problem in text order. No box at all is ``no_box`` (``truncated`` when the text was cut off).
Numbers are ASCII decimals: ints or floats, signed, with exponent, any spacing around commas.

Every regex here is linear (no nested quantifiers over the same characters) and every scan moves
forward, so a parse is linear in the (capped) region length.

Over 500 lines because the accepted answer grammar, the contract ``parse_answer`` implements, is
written out above it, and parsing, IoU and the reward are defined once for every caller.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

MAX_TEXT_CHARS = 65_536  # where think/answer tags are looked for (plain str.find, cheap)
MAX_ANSWER_CHARS = 4_000  # the region actually parsed
MAX_DEPTH = 16  # JSON nesting searched for boxes; a real answer needs 3
BOX_KEYS = ("bbox_2d", "bbox", "box", "box_2d")
LABEL_KEYS = ("label", "category")

_EMPTY = np.zeros((0, 4), dtype=np.float64)
_EMPTY.setflags(write=False)  # shared by every failed answer
_DECODER = json.JSONDecoder()  # stdlib: raw_decode tolerates trailing prose, msgspec does not
_START = re.compile(r"[\[{]")
# JSON tokens that change bracket depth, strings skipped whole (an unterminated one runs to the end).
_EXTENT_TOKEN = re.compile(r'"(?:[^"\\]|\\.)*(")?|[\[\]{}]', re.S)
_SQUARE_GROUP = re.compile(r"\[([^\[\]]*)\]")
_ANY_GROUP = re.compile(r"\[([^\[\]()]*)\]|\(([^\[\]()]*)\)")
_NUMBER = re.compile(
    r"\s*[-+]?(?:(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?|nan|inf(?:inity)?)\s*", re.ASCII | re.IGNORECASE
)
_WS = re.compile(r"\s*")
_DIGIT = re.compile(r"\d", re.ASCII)
_REF = re.compile(r"<ref>([^<]*)</ref>")  # [^<] keeps it linear on many unclosed <ref>


@dataclass(frozen=True)
class Parsed:
    """A parsed answer. ``boxes`` [N, 4] float64 x1,y1,x2,y2 as written (model coordinate space);
    ``ok`` iff N >= 1 and every box attempt was well formed; boxes is empty when not ok."""

    ok: bool
    boxes: np.ndarray
    labels: list[str | None]
    reason: str | None


@dataclass(frozen=True)
class Scored:
    """One scored answer. ``boxes`` [M, 4] original-image pixels after sanitising (empty when not
    ok); ``reward = alpha * iou + beta * format``, always finite for finite alpha, beta;
    ``label_ok``: the answer is ok and every label it wrote agrees with the sample
    (``label_agrees``)."""

    ok: bool
    boxes: np.ndarray
    iou: float
    format: float
    reward: float
    reason: str | None
    labels: tuple[str | None, ...] = field(default=())
    label_ok: bool = False


# ---------------------------------------------------------------------------- parsing


class _Collect:
    """Box attempts in text order and the first reason the answer fails."""

    def __init__(self) -> None:
        self.values: list[list[float]] = []
        self.labels: list[str | None] = []
        self.reason: str | None = None

    def fail(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason

    def add(self, values: list[float], label: str | None) -> None:
        if len(values) != 4:
            self.fail("bad_arity")
        elif not all(math.isfinite(v) for v in values):
            self.fail("nan")
        elif not (values[2] > values[0] and values[3] > values[1]):
            self.fail("reversed")
        else:
            self.values.append(values)
            self.labels.append(label)


def _as_float(v: int | float) -> float:
    try:
        return float(v)
    except OverflowError:  # a JSON int with hundreds of digits
        return math.inf


def _is_number(v: object) -> bool:
    return type(v) is int or type(v) is float  # json gives exact types; bool is not a coordinate


def _label(d: dict, inherited: str | None) -> str | None:
    for k in LABEL_KEYS:
        v = d.get(k)
        if isinstance(v, str):
            return v.strip()
    return inherited


def _walk(value: object, label: str | None, out: _Collect, depth: int = 0) -> None:
    """Collect the boxes of one decoded JSON value (grammar rule 3)."""
    if depth > MAX_DEPTH:
        out.fail("malformed")
    elif isinstance(value, list):
        if any(_is_number(v) for v in value):
            if all(_is_number(v) for v in value):
                out.add([_as_float(v) for v in value], label)
            else:
                out.fail("malformed")  # [1, 2, "3", 4], [1, [2, 3], 4]
            return
        for v in value:
            if isinstance(v, list | dict):
                _walk(v, label, out, depth + 1)
    elif isinstance(value, dict):
        label = _label(value, label)
        for k in BOX_KEYS:
            if k in value:
                box = value[k]
                if isinstance(box, list):
                    _walk(box, label, out, depth + 1)
                else:
                    out.fail("malformed")  # "bbox_2d": "1,2,3,4"
                return
        for v in value.values():
            if isinstance(v, list | dict):
                _walk(v, label, out, depth + 1)


def _extent(s: str, i: int) -> int | None:
    """End of the bracketed value starting at s[i], or None if the text ends inside it."""
    depth = 0
    for m in _EXTENT_TOKEN.finditer(s, i):
        t = m.group()[0]
        if t == "[" or t == "{":
            depth += 1
        elif t == "]" or t == "}":
            depth -= 1
            if depth == 0:
                return m.end()
        elif m.group(1) is None:
            return None  # a string that never closes: cut off
    return None


def _group_values(content: str) -> list[float] | None | str:
    """A number list -> its values; no digits -> None (prose); otherwise 'malformed'."""
    parts = content.split(",")
    if all(_NUMBER.fullmatch(p) for p in parts):
        return [float(p) for p in parts]  # float() overflows to inf, never raises here
    return "malformed" if _DIGIT.search(content) else None


def _read_groups(s: str, out: _Collect, label: str | None = None, pairs: bool = False) -> None:
    """Grammar rule 4 (and box-tag content): complete innermost groups are box attempts."""
    pattern = _ANY_GROUP if pairs else _SQUARE_GROUP
    found: list[list[float]] = []
    for m in pattern.finditer(s):
        content = m.group(1) if m.group(1) is not None else m.group(2)
        got = _group_values(content)
        if isinstance(got, str):
            out.fail(got)
        elif got is not None:
            found.append(got)
    if pairs and found and len(found) % 2 == 0 and all(len(g) == 2 for g in found):
        found = [found[j] + found[j + 1] for j in range(0, len(found), 2)]  # Qwen-VL (x1,y1),(x2,y2)
    for g in found:
        out.add(g, label)


def _read_box_tags(s: str, out: _Collect) -> bool:
    """Grammar rule 2. Returns whether the text was cut off inside a box tag."""
    pos = 0
    while (i := s.find("<box>", pos)) >= 0:
        refs = _REF.findall(s, pos, i)
        label = refs[-1].strip() if refs else None
        j = s.find("</box>", i + 5)
        content = s[i + 5 :] if j < 0 else s[i + 5 : j]
        if j >= 0 and content.strip() and not _ANY_GROUP.search(content):
            content = f"[{content}]"  # <box>1, 2, 3, 4</box>
        _read_groups(content, out, label, pairs=True)
        if j < 0:
            return True
        pos = j + 6
    return False


def _read_cut_list(s: str, i: int, out: _Collect) -> None:
    """A list cut off before its end: its complete elements keep their labels (``[{"bbox_2d": ...,
    "label": "car"}, {"bbox_2d": [5, 6``), the rest is read by rule 4."""
    j = i + 1
    while True:
        j = _WS.match(s, j).end()
        try:
            value, j = _DECODER.raw_decode(s, j)
        except (ValueError, RecursionError):
            break
        if _is_number(value):
            return  # a flat [x1, y1, ... cut off: not a complete box
        _walk(value, None, out)
        j = _WS.match(s, j).end()
        if not s.startswith(",", j):
            break
        j += 1
    _read_groups(s[j:], out)


def _read_json(s: str, out: _Collect) -> bool:
    """Grammar rules 3 and 4. Returns whether the text was cut off inside a value."""
    pos = 0
    while m := _START.search(s, pos):
        i = m.start()
        try:
            value, end = _DECODER.raw_decode(s, i)
        except (ValueError, RecursionError):  # JSONDecodeError is a ValueError
            end = _extent(s, i)
            if end is None:
                _read_cut_list(s, i, out) if s[i] == "[" else _read_groups(s[i:], out)
                return True
            _read_groups(s[i:end], out)
        else:
            _walk(value, None, out)
        pos = end
    return False


def _region(text: str) -> tuple[str, bool]:
    """The answer part of the text and whether it was cut off (grammar rule 1)."""
    text = text[:MAX_TEXT_CHARS]
    k = text.rfind("</think>")
    if k >= 0:
        text = text[k + len("</think>") :]
    elif (k := text.find("<think>")) >= 0:
        return text[:k], True
    a = text.find("<answer>")
    if a >= 0:
        text = text[a + len("<answer>") :]
        e = text.find("</answer>")
        if e >= 0:
            text = text[:e]
    return text[:MAX_ANSWER_CHARS], len(text) > MAX_ANSWER_CHARS


def parse_answer(text: str) -> Parsed:
    """Boxes written in a model's answer, by the grammar in the module docstring. Never raises."""
    if not isinstance(text, str):
        return Parsed(False, _EMPTY, [], "not_text")
    region, cut = _region(text)
    out = _Collect()
    if "<box>" in region:
        cut = _read_box_tags(region, out) or cut
    else:
        cut = _read_json(region, out) or cut
    if out.reason is not None:
        return Parsed(False, _EMPTY, [], out.reason)
    if not out.values:
        return Parsed(False, _EMPTY, [], "truncated" if cut else "no_box")
    return Parsed(True, np.array(out.values, dtype=np.float64), out.labels, None)


# ---------------------------------------------------------------------------- boxes


def sanitize(boxes: np.ndarray, width: float, height: float) -> tuple[np.ndarray, str | None]:
    """Pixel boxes [N, 4] -> (boxes clipped to [0, W] x [0, H], None), or (empty, reason).

    Rules, checked over all boxes in this order; any failing box fails the answer:
    ``no_box`` (N = 0), ``bad_arity`` (not [N, 4]), ``bad_image_size`` (W or H not finite and > 0),
    ``nan`` (a non-finite coordinate), ``reversed`` (x2 <= x1 or y2 <= y1: reversed or degenerate),
    ``absurd`` (a coordinate beyond 2x the image size or below -1x it, or less than half the box's
    area inside the image). What passes is clipped to the image.
    """
    try:
        b = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return _EMPTY, "bad_arity"
    if b.ndim != 2 or b.shape[1] != 4:
        return _EMPTY, "bad_arity"
    if b.shape[0] == 0:
        return _EMPTY, "no_box"
    try:
        w, h = float(width), float(height)
    except (TypeError, ValueError, OverflowError):
        return _EMPTY, "bad_image_size"
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        return _EMPTY, "bad_image_size"
    if not np.isfinite(b).all():
        return _EMPTY, "nan"
    if ((b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])).any():
        return _EMPTY, "reversed"
    xs, ys = b[:, 0::2], b[:, 1::2]
    if (xs > 2 * w).any() or (xs < -w).any() or (ys > 2 * h).any() or (ys < -h).any():
        return _EMPTY, "absurd"
    clipped = np.empty_like(b)
    clipped[:, 0::2] = np.clip(xs, 0.0, w)
    clipped[:, 1::2] = np.clip(ys, 0.0, h)
    with np.errstate(all="ignore"):  # areas of boxes on a 1e300-pixel image may overflow
        area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        inside = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
        if not (inside >= 0.5 * area).all():
            return _EMPTY, "absurd"
    return clipped, None


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every pair: [N, 4] x [M, 4] xyxy -> [N, M] in [0, 1].

    Exclusive edges (area = (x2 - x1) * (y2 - y1), as COCO). A reversed box counts as area 0;
    0 where the union is 0 or not finite (NaN boxes never produce NaN IoU).
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    with np.errstate(all="ignore"):
        lt = np.maximum(a[:, None, :2], b[None, :, :2])  # [N, M, 2]
        rb = np.minimum(a[:, None, 2:], b[None, :, 2:])  # [N, M, 2]
        wh = np.clip(rb - lt, 0.0, None)
        inter = wh[..., 0] * wh[..., 1]  # [N, M]
        area_a = np.clip(a[:, 2] - a[:, 0], 0.0, None) * np.clip(a[:, 3] - a[:, 1], 0.0, None)
        area_b = np.clip(b[:, 2] - b[:, 0], 0.0, None) * np.clip(b[:, 3] - b[:, 1], 0.0, None)
        union = area_a[:, None] + area_b[None, :] - inter
        ok = np.isfinite(union) & (union > 0) & np.isfinite(inter)
        iou = np.divide(inter, union, out=np.zeros_like(inter), where=ok)
    return np.clip(iou, 0.0, 1.0)


def match_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Multi-box IoU: one-to-one matching maximising total IoU, summed and divided by
    max(#pred, #gt), so a missed box and an extra box both cost.

    Matching is Hungarian (``linear_sum_assignment``), not greedy: greedily taking the best pair
    first can lock out a better overall assignment (pred A fits gt X best, but A->Y plus B->X beats
    A->X plus B->Y), which would make the reward depend on the order of a greedy tie-break rather
    than on the answer. Pred empty -> 0.0; gt empty -> 0.0 unless pred is also empty (1.0:
    nothing to find and nothing claimed; does not arise from validated samples).
    """
    m = iou_matrix(pred, gt)  # [N, M]
    n_pred, n_gt = m.shape
    if n_pred == 0 or n_gt == 0:
        return 1.0 if n_pred == n_gt else 0.0
    rows, cols = linear_sum_assignment(m, maximize=True)
    return float(m[rows, cols].sum() / max(n_pred, n_gt))


# ---------------------------------------------------------------------------- rewards


def format_reward(parsed: Parsed, sanitize_reason: str | None) -> float:
    """1.0 when the answer parsed and its boxes survived ``sanitize``, else 0.0."""
    return 1.0 if parsed.ok and sanitize_reason is None else 0.0


def iou_reward(pred: np.ndarray, gt: np.ndarray) -> float:
    """The accuracy reward: ``match_iou`` of pixel boxes, in [0, 1]."""
    return match_iou(pred, gt)


def total_reward(iou: float, fmt: float, alpha: float = 1.0, beta: float = 1.0) -> float:
    """alpha * IoU + beta * format (VLM-R1's weights default to 1 and 1). Elementwise on arrays,
    tensors and polars expressions too."""
    return alpha * iou + beta * fmt


def label_agrees(label: str | None, category: str | None, prompt_text: str) -> bool:
    """An answer's label is plausible if absent, or if it names the sample's category or appears in
    its expression (case, spaces and underscores ignored)."""
    if label is None or not label.strip():
        return True

    def norm(s: str) -> str:
        return " ".join(s.lower().replace("_", " ").split())

    lab = norm(label)
    cat = norm(category) if category else ""
    return bool(cat and (lab == cat or cat in lab or lab in cat)) or lab in norm(prompt_text)


def score_answer(
    text: str,
    gt_boxes: np.ndarray,
    width: float,
    height: float,
    to_pixels: Callable[[np.ndarray], np.ndarray] | None = None,
    alpha: float = 1.0,
    beta: float = 1.0,
    category: str | None = None,
    prompt_text: str = "",
) -> Scored:
    """Parse -> to_pixels -> sanitize -> match_iou -> reward, for one answer. Never raises.

    ``to_pixels`` is the model adapter's map from its coordinate space to original-image pixels
    (identity if None; ``Adapter.pixel_mapper(size, completion.input_size)``); if it raises or
    returns the wrong shape the answer fails (``convert_error``). Unreadable ``gt_boxes`` score
    IoU 0 with reason ``bad_gt`` (a caller bug, kept visible). ``category`` and ``prompt_text``
    are the sample's, for ``label_ok``.
    """
    parsed = parse_answer(text)
    if not parsed.ok:
        return Scored(False, _EMPTY, 0.0, 0.0, total_reward(0.0, 0.0, alpha, beta), parsed.reason)
    pixels = parsed.boxes
    if to_pixels is not None:
        try:
            pixels = np.asarray(to_pixels(parsed.boxes.copy()), dtype=np.float64)
        except Exception:  # foreign adapter code: a failed conversion is a failed answer, not a crash
            pixels = None
        if pixels is None or pixels.shape != parsed.boxes.shape:
            return Scored(False, _EMPTY, 0.0, 0.0, total_reward(0.0, 0.0, alpha, beta), "convert_error")
    clean, reason = sanitize(pixels, width, height)
    fmt = format_reward(parsed, reason)
    if reason is not None:
        return Scored(False, _EMPTY, 0.0, fmt, total_reward(0.0, fmt, alpha, beta), reason)
    try:
        gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    except (TypeError, ValueError, OverflowError):
        gt = _EMPTY
    iou = iou_reward(clean, gt) if len(gt) else 0.0
    return Scored(
        True,
        clean,
        iou,
        fmt,
        total_reward(iou, fmt, alpha, beta),
        None if len(gt) else "bad_gt",
        tuple(parsed.labels),
        all(label_agrees(lb, category, prompt_text) for lb in parsed.labels),
    )


# ---------------------------------------------------------------------------- group signal

ZERO_SPREAD = 1e-6  # a group's reward std below this: no spread, every GRPO advantage 0


def no_spread(std, n):
    """The trainer's zero-spread rule, defined once: a group with fewer than two scorable answers,
    or whose rewards' sample standard deviation (Bessel-corrected, as the advantages divide by) is
    below ``ZERO_SPREAD``, gives every answer advantage 0. Elementwise on numpy arrays, torch
    tensors and polars expressions alike (``train.losses.group_advantages`` and ``curate tier``)."""
    return (n < 2) | (std < ZERO_SPREAD)


def no_signal(iou, fmt, alpha: float = 1.0, beta: float = 1.0) -> bool:
    """Whether GRPO sees no signal in one group of answers: their rewards ``total_reward(iou, fmt)``
    (the trainer's own, with its alpha and beta) do not spread (``no_spread``). IoUs 0.27-0.33 do
    spread (advantages up to +-1.5), and so do all-IoU-0 answers of which some fail the format."""
    r = total_reward(np.asarray(iou, dtype=np.float64), np.asarray(fmt, dtype=np.float64), alpha, beta)
    r = r[np.isfinite(r)]
    std = float(np.std(r, ddof=1)) if r.size >= 2 else 0.0
    return bool(no_spread(std, r.size))
