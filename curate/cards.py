"""A sample's card: what the scorer saw, for the gallery of `curate report`, `curate show` and the
train report.

A card is the image with the ground-truth boxes (solid green) and the G answers (dashed, one colour
each, labelled with their IoU) drawn over it, and the sample's numbers. Where the label quality is
below ``curate.tier.NOISE_QUALITY`` (or the sample is flagged label_noise) the answers' consensus
boxes (curate/label_quality.py) are drawn too, solid white, beside the annotation, and the card
names the suspected kind (location, label, missing). ``digest`` names a card's image file by
everything drawn on it, so a rerun draws nothing it drew before.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass, field

import numpy as np

STYLE_VERSION = 2  # bump when the drawing changes: every card file is redrawn
FULL_MIN_WIDTH = 640  # small images are enlarged to this width for the full-size view
GT_COLOR = (0, 200, 0)
CONSENSUS_COLOR = (255, 255, 255)
ANSWER_COLORS = (
    (230, 25, 75),
    (67, 99, 216),
    (245, 130, 49),
    (145, 30, 180),
    (66, 212, 244),
    (240, 50, 230),
    (255, 225, 25),
    (154, 99, 36),
)


@dataclass(frozen=True)
class Answer:
    k: int
    text: str
    parsed_ok: bool
    boxes: list[list[float]]
    iou: float
    fail_reason: str | None = None
    mean_logprob: float | None = None
    label_ok: bool = True


@dataclass
class Card:
    sample_id: str
    dataset: str
    split: str
    task: str
    prompt_text: str
    category: str | None
    condition: str
    image_path: str | None
    width: int
    height: int
    gt_boxes: list[list[float]]
    run_id: str | None = None  # None: the sample was never scored
    iou_mean: float | None = None
    iou_var: float | None = None
    p_sem: float | None = None
    s_diff: float | None = None
    tier: str | None = None  # None: scored, not tiered
    kept: bool | None = None
    filter_reason: str | None = None
    label_quality: float | None = None
    label_issue: str | None = None  # location / label / missing (curate/label_quality.py)
    answers: list[Answer] = field(default_factory=list)

    @property
    def consensus_boxes(self) -> list[list[float]]:
        """The answers' consensus boxes, drawn where a label issue is suspected (else none)."""
        from curate.label_quality import answer_weight, consensus
        from curate.tier import NOISE_QUALITY

        suspect = self.label_quality is not None and self.label_quality < NOISE_QUALITY
        if self.label_issue is None or not (self.filter_reason == "label_noise" or suspect):
            return []

        boxes = [np.asarray(a.boxes, dtype=np.float64).reshape(-1, 4) for a in self.answers]
        w = [answer_weight(a.mean_logprob, a.parsed_ok) for a in self.answers]
        cons = consensus(boxes, np.array(w), np.array([a.label_ok for a in self.answers]), len(self.answers))
        return cons.boxes.tolist()

    @property
    def reason(self) -> str:
        """The filter value: the flag, 'kept', or 'untiered'."""
        if self.kept is None:
            return "untiered"
        return self.filter_reason or "kept"


# ----------------------------------------------------------------------------------------------
# drawing (Pillow)


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _base_image(card: Card, width: int):
    """The sample's image resized to ``width`` (a grey canvas saying why when it cannot be read)."""
    from PIL import Image, ImageDraw

    w0, h0 = card.width or 640, card.height or 360
    size = (width, max(1, round(h0 * width / w0)))
    try:
        if not card.image_path:
            raise OSError("no image row")
        with Image.open(card.image_path) as im:
            return im.convert("RGB").resize(size, Image.Resampling.BILINEAR)
    except (OSError, ValueError) as e:
        im = Image.new("RGB", size, (90, 90, 90))
        ImageDraw.Draw(im).text(
            (8, 8),
            f"image unreadable: {type(e).__name__}",
            fill=(255, 255, 255),
            font=_font(max(10, width // 40)),
        )
        return im


def _dashed_rect(draw, box, color, width: int, dash: int, phase: int) -> None:
    """A rectangle outline of dashes, ``width`` pixels thick inside the box (as Pillow's solid one)."""
    x1, y1, x2, y2 = (round(v) for v in box)
    w = width
    # the outline walked clockwise from the top-left corner: (length, run [a, b) -> its rectangle)
    edges = (
        (x2 - x1 + 1, lambda a, b: (x1 + a, y1, x1 + b - 1, y1 + w - 1)),
        (y2 - y1 + 1, lambda a, b: (x2 - w + 1, y1 + a, x2, y1 + b - 1)),
        (x2 - x1 + 1, lambda a, b: (x2 - b + 1, y2 - w + 1, x2 - a, y2)),
        (y2 - y1 + 1, lambda a, b: (x1, y2 - b + 1, x1 + w - 1, y2 - a)),
    )
    t = phase
    for length, run in edges:
        pos = 0
        while pos < length:
            end = min(length, pos + dash - t % dash)
            if (t // dash) % 2 == 0:
                draw.rectangle(run(pos, end), fill=color)
            t += end - pos
            pos = end


def draw_boxes(im, card: Card, scale: float, labels: bool = True):
    """Draw the ground truth (solid green) and each parsed answer (dashed, its own colour, labelled
    ``k: IoU``) on ``im``, whose pixels are the original image's times ``scale``. Returns ``im``."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(im)
    lw = max(2, round(min(im.size) / 180))
    font = _font(max(10, min(18, round(im.width / 45))))

    def px(b):  # [x1, y1, x2, y2) in original pixels -> the drawn pixels, inclusive
        return [
            b[0] * scale,
            b[1] * scale,
            max(b[0] * scale, b[2] * scale - 1),
            max(b[1] * scale, b[3] * scale - 1),
        ]

    for b in card.gt_boxes:
        draw.rectangle(px(b), outline=GT_COLOR, width=lw + 2)  # wider than the dashes: visible under them
    for b in card.consensus_boxes:  # what the answers agree on, beside the annotation it disputes
        draw.rectangle(px(b), outline=CONSENSUS_COLOR, width=lw + 1)
    taken: list[tuple[float, float, float, float]] = []
    for a in card.answers:
        color = ANSWER_COLORS[a.k % len(ANSWER_COLORS)]
        for b in a.boxes:
            _dashed_rect(draw, px(b), color, lw, dash=3 * lw + 2, phase=a.k * lw)
        if labels and a.boxes:
            text = f"{a.k}: {a.iou:.2f}"
            x1, y1 = px(a.boxes[0])[:2]
            left, top, right, bottom = draw.textbbox((0, 0), text, font=font)
            w, h = right - left + 4, bottom - top + 3
            x, y = min(max(0, x1), im.width - w), y1 - h if y1 - h >= 0 else y1
            for _ in range(len(card.answers) + 1):  # stack labels that would overlap
                if not any(x < q[2] and q[0] < x + w and y < q[3] and q[1] < y + h for q in taken):
                    break
                y += h
            taken.append((x, y, x + w, y + h))
            draw.rectangle([x, y, x + w - 1, y + h - 1], fill=color)
            dark = sum(color) > 450
            draw.text(
                (x + 2 - left, y + 1 - top), text, fill=(0, 0, 0) if dark else (255, 255, 255), font=font
            )
    return im


def card_image(card: Card, width: int, labels: bool = True):
    im = _base_image(card, width)
    return draw_boxes(im, card, width / (card.width or 640), labels)


def full_width(card: Card) -> int:
    return max(card.width or 640, FULL_MIN_WIDTH)


def fmt(v, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def numbers(card: Card) -> list[tuple[str, str]]:
    """The card's numbers as (label, value) lines: what `curate show` prints and the PNG lists."""
    return [
        ("sample", card.sample_id),
        ("dataset", f"{card.dataset} / {card.split} ({card.task})"),
        ("condition", card.condition),
        ("prompt", card.prompt_text),
        ("category", card.category or "-"),
        ("score run", card.run_id or "not scored"),
        ("S_diff", fmt(card.s_diff)),
        ("tier", card.tier or "-"),
        ("filter", card.reason if card.run_id else "-"),
        ("P_sem", fmt(card.p_sem)),
        ("IoU mean", fmt(card.iou_mean)),
        ("IoU variance", fmt(card.iou_var, 4)),
        ("label quality", fmt(card.label_quality)),
        ("label issue", card.label_issue or "-"),
        ("answers (G)", str(len(card.answers))),
    ]


def answer_line(a: Answer) -> str:
    if not a.parsed_ok:
        return f"unparsed ({a.fail_reason or 'no box'})"
    return f"IoU {a.iou:.3f}, {len(a.boxes)} box{'es' if len(a.boxes) != 1 else ''}"


def card_png(card: Card) -> bytes:
    """`curate show`'s picture: the full-size drawing with a panel of the numbers on its right."""
    from PIL import Image, ImageDraw

    im = card_image(card, full_width(card))
    font, small = _font(15), _font(13)
    lines = numbers(card)
    panel_w, line_h = 420, 21
    height = max(im.height, 20 + line_h * (len(lines) + len(card.answers) + 3))
    out = Image.new("RGB", (im.width + panel_w, height), (255, 255, 255))
    out.paste(im, (0, 0))
    d = ImageDraw.Draw(out)
    x, y = im.width + 14, 10

    def clip(s: str, n: int = 44) -> str:
        return s if len(s) <= n else s[: n - 1] + "…"

    for label, value in lines:
        d.text((x, y), label, fill=(90, 90, 90), font=small)
        d.text((x + 110, y), clip(value, 36), fill=(0, 0, 0), font=font)
        y += line_h
    y += 6
    d.rectangle([x, y + 3, x + 28, y + 15], outline=GT_COLOR, width=3)
    d.text((x + 36, y), "ground truth", fill=(0, 0, 0), font=small)
    y += line_h
    if card.consensus_boxes:
        d.rectangle([x, y + 3, x + 28, y + 15], outline=(0, 0, 0), width=3)
        d.text(
            (x + 36, y),
            f"consensus of the answers (suspected: {card.label_issue})",
            fill=(0, 0, 0),
            font=small,
        )
        y += line_h
    for a in card.answers:
        c = ANSWER_COLORS[a.k % len(ANSWER_COLORS)]
        _dashed_rect(d, [x, y + 3, x + 28, y + 15], c, 3, 5, 0)
        d.text((x + 36, y), clip(f"answer {a.k}: {answer_line(a)}"), fill=(0, 0, 0), font=small)
        y += line_h
    buf = io.BytesIO()
    out.save(buf, format="PNG")
    return buf.getvalue()


def digest(card: Card) -> str:
    try:
        st = os.stat(card.image_path) if card.image_path else None
        stamp = [st.st_size, st.st_mtime_ns] if st else None
    except OSError:
        stamp = None
    key = [
        STYLE_VERSION,
        card.image_path,
        stamp,
        card.width,
        card.height,
        card.gt_boxes,
        [(a.k, a.boxes, round(a.iou, 4)) for a in card.answers],
        [[round(v, 2) for v in b] for b in card.consensus_boxes],
    ]
    return hashlib.sha1(json.dumps(key).encode()).hexdigest()[:20]


def jpeg(im) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=90)
    return buf.getvalue()
