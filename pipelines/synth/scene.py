"""One synthetic driving frame: layout, drawing, and the latent factors of every object.

A scene is laid out first (boxes only, so placements that would bury an earlier object can be
redrawn), then painted far to near with PIL primitives. Every object and every distractor is also
painted into its own mask; the painter's order gives an id map, from which the occlusion of each
object is *measured* (share of its in-image pixels covered by something nearer), not guessed.

Boxes are ``(x1, y1, x2, y2)`` float pixels, exclusive right/bottom edge. ``SceneObject.bbox`` is the
tight box of the object's own drawn pixels inside the image, so ``truncated`` (the object crosses
the border) holds exactly when that box touches the border: objects that do not cross are kept at
least ``MARGIN`` pixels inside.

Determinism: only ``Generator.random`` / ``integers`` are drawn (bit-identical on every platform),
image arithmetic is integer or plain float multiply/add (no transcendental ufuncs whose SIMD
paths differ between CPUs), and nothing depends on dict or set order.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from pipelines.synth.painters import (
    COLOURS,
    LIGHT_STATES,
    PAINTERS,
    Box,
    Pen,
    paint_lights,
    pil_box,
    round_px,
)

MARGIN = 2  # px an untruncated object keeps from the border


@dataclass(frozen=True)
class Spec:
    """How a kind of object is drawn and placed."""

    aspect: float  # width / height
    height: float  # height as a share of the frame height at the bottom row (perspective scale 1)
    zone: str  # "road", "side" (verge/sidewalk), "any", "pole" (mounted on a pole at the verge)
    colours: tuple[str, ...] = ()  # colour names an instance draws from (empty: fixed look)


SPECS: dict[str, Spec] = {
    "car": Spec(2.0, 0.30, "road", ("red", "blue", "white", "black", "silver", "green", "yellow", "brown")),
    "truck": Spec(2.3, 0.42, "road", ("white", "gray", "orange", "blue", "green", "red")),
    "bus": Spec(3.0, 0.40, "road", ("yellow", "red", "blue", "green", "white")),
    "pedestrian": Spec(
        0.36, 0.55, "any", ("red", "blue", "green", "yellow", "white", "black", "orange", "purple")
    ),
    "cyclist": Spec(0.9, 0.50, "road", ("red", "blue", "green", "yellow", "white", "black", "orange")),
    "bicycle": Spec(1.6, 0.25, "side", ("red", "blue", "black", "green")),
    "motorcycle": Spec(1.7, 0.28, "road", ("red", "black", "blue")),
    "traffic_cone": Spec(0.6, 0.16, "road"),
    "traffic_light": Spec(0.4, 0.20, "pole"),
    "sign_mandatory": Spec(1.0, 0.15, "pole"),
    "sign_prohibitory": Spec(1.0, 0.15, "pole"),
    "sign_warning": Spec(1.1, 0.15, "pole"),
    "debris": Spec(1.8, 0.08, "road", ("brown", "gray")),
    "stroller": Spec(0.9, 0.25, "side", ("pink", "purple", "blue")),
    "dog": Spec(1.5, 0.17, "any", ("brown", "black", "white")),
    "barrier": Spec(3.0, 0.16, "road"),
    "suitcase": Spec(0.7, 0.13, "any", ("black", "red", "blue", "silver")),
}
KINDS = tuple(SPECS)
DISTRACTORS: dict[str, Spec] = {
    "tree": Spec(0.7, 0.75, "side"),
    "lamp": Spec(0.25, 0.95, "side"),
    "bush": Spec(2.0, 0.14, "side"),
    "billboard": Spec(1.6, 0.32, "side"),
}
TIMES = ("day", "dusk", "night")


@dataclass(frozen=True)
class Conditions:
    """Per-image factors: ``timeofday`` day/dusk/night, ``fog`` blend share at the horizon (0 = none),
    ``rain`` streaks, ``clutter`` = number of distractor objects (trees, lamps, bushes, billboards)."""

    timeofday: str = "day"
    fog: float = 0.0
    rain: bool = False
    clutter: int = 0

    @property
    def night(self) -> bool:
        return self.timeofday == "night"


@dataclass(frozen=True)
class SceneObject:
    kind: str
    bbox: Box  # tight box of the drawn pixels inside the image
    extent: Box  # full geometric box, may cross the border
    depth: float  # ground-contact row; larger = nearer (the drawing order)
    colour: str | None
    occlusion: float  # share of the object's in-image pixels hidden by nearer things
    truncated: bool  # crosses the image border (iff bbox touches it)
    truncation: float  # share of the extent outside the image (0 when not truncated)
    size: float  # bbox area / image area
    pixels: int  # own in-image pixel count (the COCO "area")
    light: str | None = None  # traffic lights: the lit lamp
    facing: int = 1  # +1 front to the right, -1 to the left

    @property
    def cx(self) -> float:
        return (self.bbox[0] + self.bbox[2]) / 2


@dataclass
class Scene:
    image: Image.Image
    objects: list[SceneObject]
    conditions: Conditions
    horizon: float
    lanes: list[tuple[tuple[float, float], tuple[float, float]]]  # visible lane lines, end points

    @property
    def width(self) -> int:
        return self.image.width

    @property
    def height(self) -> int:
        return self.image.height


# ----------------------------------------------------------------------------------------------
# layout


@dataclass
class _Draft:
    kind: str
    extent: Box
    depth: float
    colour: str | None
    facing: int
    variant: int
    distractor: bool = False
    light: str | None = None
    pole: tuple[float, float, float] | None = None  # x, top, bottom of a mounting pole
    jitter: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Road:
    horizon: float
    vx: float  # vanishing point x
    left: float  # road edge x at the bottom row
    right: float

    def edges(self, y: float, h: int) -> tuple[float, float]:
        t = max(0.0, (y - self.horizon) / (h - self.horizon))
        return self.vx + t * (self.left - self.vx), self.vx + t * (self.right - self.vx)


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(rng.random())


def _pick(rng: np.random.Generator, items: Sequence[str], weights: Sequence[float] | None = None) -> str:
    if weights is None:
        return items[int(rng.integers(len(items)))]
    total = float(sum(weights))
    r, acc = float(rng.random()) * total, 0.0
    for it, w in zip(items, weights, strict=True):
        acc += w
        if r < acc:
            return it
    return items[-1]


def _covered(far: Box, near: Box) -> float:
    """Share of the far box's area inside the near box."""
    iw = min(far[2], near[2]) - max(far[0], near[0])
    ih = min(far[3], near[3]) - max(far[1], near[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    return iw * ih / max(1e-9, (far[2] - far[0]) * (far[3] - far[1]))


def _place(
    rng: np.random.Generator,
    kind: str,
    spec: Spec,
    road: Road,
    w_img: int,
    h_img: int,
    scale: float,
    p_truncate: float,
    nearest: float = 1.0,
) -> tuple[Box, float, tuple[float, float, float] | None]:
    """Sample an extent for one object: (extent, depth, pole). ``nearest`` caps the perspective scale."""
    hz = road.horizon
    s = _u(rng, 0.16, nearest)
    y_b = hz + s * (h_img - hz)
    h = max(2.0, spec.height * scale * h_img * s)
    w = max(3.0, spec.aspect * h)
    if w > w_img * 0.8:  # keep every object clearly smaller than the frame
        w, h = w_img * 0.8, w_img * 0.8 / spec.aspect
    lo, hi = road.edges(y_b, h_img)
    zone = spec.zone
    if zone == "any":
        zone = "road" if rng.random() < 0.4 else "side"
    if zone == "road":
        cx = _u(rng, lo + 0.15 * (hi - lo), hi - 0.15 * (hi - lo))
    else:
        left = rng.random() < 0.5
        cx = (
            _u(rng, max(-0.1 * w_img, lo - 0.35 * w_img), lo - w / 2)
            if left
            else _u(rng, hi + w / 2, hi + 0.35 * w_img)
        )
    pole = None
    if spec.zone == "pole":
        pole_h = 0.32 * h_img * s * scale
        y2 = y_b - pole_h
        pole = (cx, y2, y_b)
    else:
        y2 = y_b
    ext = [cx - w / 2, y2 - h, cx + w / 2, y2]
    if rng.random() < p_truncate:
        side = _pick(rng, ("left", "right", "bottom") if spec.zone != "pole" else ("left", "right"))
        out = _u(rng, 0.18, 0.45)
        if side == "left":
            ext[0], ext[2] = -out * w, (1 - out) * w
        elif side == "right":
            ext[0], ext[2] = w_img - (1 - out) * w, w_img + out * w
        else:
            ext[1], ext[3] = h_img - (1 - out) * h, h_img + out * h
            y_b = max(y_b, ext[3])
        # the other axes stay inside
        if side != "bottom":
            ext[1], ext[3] = _fit(ext[1], ext[3], h_img)
        else:
            ext[0], ext[2] = _fit(ext[0], ext[2], w_img)
    else:
        ext[0], ext[2] = _fit(ext[0], ext[2], w_img)
        ext[1], ext[3] = _fit(ext[1], ext[3], h_img)
    if pole is not None:
        pole = ((ext[0] + ext[2]) / 2, ext[3], y_b)
    return (ext[0], ext[1], ext[2], ext[3]), y_b, pole


def _fit(a: float, b: float, limit: int) -> tuple[float, float]:
    """Shift [a, b) to lie MARGIN px inside [0, limit), shrinking it if it cannot."""
    span = min(b - a, limit - 2 * MARGIN - 1)
    if a < MARGIN:
        a = float(MARGIN)
    if a + span > limit - MARGIN - 1:
        a = limit - MARGIN - 1 - span
    return a, a + span


# ----------------------------------------------------------------------------------------------
# the scene


DRIVING_MIX: dict[str, float] = {
    "car": 5.0,
    "pedestrian": 3.0,
    "truck": 1.5,
    "bus": 0.8,
    "cyclist": 1.0,
    "bicycle": 0.4,
    "motorcycle": 0.5,
    "traffic_light": 0.9,
    "sign_mandatory": 0.4,
    "sign_prohibitory": 0.4,
    "sign_warning": 0.4,
    "traffic_cone": 0.5,
}


def sample_conditions(
    rng: np.random.Generator, *, p_night: float = 0.25, p_fog: float = 0.2, p_rain: float = 0.2
) -> Conditions:
    r = float(rng.random())
    tod = "night" if r < p_night else ("dusk" if r < p_night + 0.1 else "day")
    fog = round(_u(rng, 0.25, 0.6), 3) if rng.random() < p_fog else 0.0
    rain = bool(rng.random() < p_rain)
    clutter = int(rng.integers(0, 7))
    return Conditions(tod, fog, rain, clutter)


def scene(
    rng: np.random.Generator,
    width: int = 320,
    height: int = 180,
    *,
    mix: Mapping[str, float] = DRIVING_MIX,
    n_objects: tuple[int, int] = (3, 9),
    require: Sequence[str] = (),
    conditions: Conditions | None = None,
    scale: Mapping[str, float] | None = None,
    p_truncate: float = 0.12,
    max_cover: float = 0.6,
) -> Scene:
    """Render one driving frame and return it with every visible object's latent factors.

    ``mix`` weights the kinds drawn (see ``SPECS``); ``require`` kinds are always included;
    ``n_objects`` is the inclusive range of objects attempted (placements that would hide more than
    ``max_cover`` of an earlier box are retried, then dropped); ``scale`` enlarges kinds (CCTSDB signs).
    Objects left with no visible pixel are not returned (nobody could annotate them).
    """
    cond = conditions if conditions is not None else sample_conditions(rng)
    scale = scale or {}
    kinds = sorted(mix)
    weights = [mix[k] for k in kinds]
    hz = height * _u(rng, 0.36, 0.46)
    vx = width * _u(rng, 0.40, 0.60)
    road = Road(hz, vx, width * _u(rng, -0.35, 0.05), width * _u(rng, 0.95, 1.35))

    n = int(rng.integers(n_objects[0], n_objects[1] + 1))
    wanted = list(require) + [_pick(rng, kinds, weights) for _ in range(max(0, n - len(require)))]
    drafts: list[_Draft] = []
    for kind in wanted:
        spec = SPECS[kind]
        for _ in range(20):
            ext, depth, pole = _place(rng, kind, spec, road, width, height, scale.get(kind, 1.0), p_truncate)
            if all(_ok(ext, depth, d, max_cover) for d in drafts):
                break
        else:
            continue
        drafts.append(_draft(rng, kind, spec, ext, depth, pole))
    for _ in range(cond.clutter):
        kind = _pick(rng, sorted(DISTRACTORS))
        for _ in range(20):  # distractors may hide objects, but no more than other objects may
            ext, depth, _pole = _place(
                rng, kind, DISTRACTORS[kind], road, width, height, 1.0, 0.1, nearest=0.8
            )
            if all(_ok(ext, depth, d, max_cover) for d in drafts):
                break
        else:
            continue
        drafts.append(_draft(rng, kind, DISTRACTORS[kind], ext, depth, None, distractor=True))
    order = sorted(range(len(drafts)), key=lambda i: (drafts[i].depth, i))
    return _render(rng, width, height, road, cond, [drafts[i] for i in order])


def _ok(ext: Box, depth: float, other: _Draft, max_cover: float) -> bool:
    far, near = (ext, other.extent) if depth <= other.depth else (other.extent, ext)
    return _covered(far, near) <= max_cover


def _draft(rng, kind, spec, ext, depth, pole, distractor: bool = False) -> _Draft:
    colour = _pick(rng, spec.colours) if spec.colours else None
    facing = 1 if rng.random() < 0.5 else -1
    variant = int(rng.integers(0, 12))
    light = _pick(rng, LIGHT_STATES) if kind == "traffic_light" else None
    jitter = (_u(rng, 0.6, 1.4), _u(rng, 0.6, 1.4), _u(rng, 0.6, 1.4))
    return _Draft(kind, ext, depth, colour, facing, variant, distractor, light, pole, jitter)


def _background(rng, img: Image.Image, road: Road, cond: Conditions) -> list:
    w, h = img.size
    d = ImageDraw.Draw(img)
    hz = round_px(road.horizon)
    top, bottom = (80, 140, 215), (175, 205, 235)
    for y in range(hz + 1):  # integer sky gradient
        t = y * 256 // max(1, hz)
        d.line([(0, y), (w, y)], fill=tuple(a + (b - a) * t // 256 for a, b in zip(top, bottom, strict=True)))
    d.rectangle((0, hz, w, h), fill=(95, 135, 75) if rng.random() < 0.5 else (150, 145, 135))
    x = -int(rng.integers(0, 20))
    while x < w:  # far buildings on the horizon
        bw, bh = int(rng.integers(14, 40)), int(rng.integers(6, max(8, hz // 2)))
        g = int(rng.integers(120, 190))
        d.rectangle((x, hz - bh, x + bw, hz), fill=(g, g - 5, g - 12))
        x += bw + int(rng.integers(0, 12))
    d.polygon([(road.vx - 2, hz), (road.vx + 2, hz), (road.right, h), (road.left, h)], fill=(92, 92, 98))
    lanes = []
    n_lanes = int(rng.integers(2, 4))
    for i in range(n_lanes + 1):
        xb = road.left + (road.right - road.left) * i / n_lanes
        top_pt = (road.vx + (xb - road.vx) * 0.04, road.horizon + 0.04 * (h - road.horizon))
        lanes.append((top_pt, (xb, float(h))))
        dashed = 0 < i < n_lanes
        k = 0.04
        while k < 1.0:
            k2 = min(1.0, k + (0.08 if dashed else 1.0))
            p0 = (road.vx + (xb - road.vx) * k, road.horizon + k * (h - road.horizon))
            p1 = (road.vx + (xb - road.vx) * k2, road.horizon + k2 * (h - road.horizon))
            d.line(
                [p0, p1], fill=(235, 235, 225) if dashed else (240, 220, 90), width=max(1, round_px(3 * k2))
            )
            k = k2 + (0.07 if dashed else 1.0)
    return lanes


def _render(rng, w: int, h: int, road: Road, cond: Conditions, drafts: list[_Draft]) -> Scene:
    img = Image.new("RGB", (w, h))
    lanes = _background(rng, img, road, cond)
    canvas = ImageDraw.Draw(img)
    label = np.full((h, w), -1, dtype=np.int16)  # index of the nearest thing painted at each pixel
    own = np.zeros(len(drafts), dtype=np.int64)
    boxes: list[tuple[int, int, int, int] | None] = []
    for i, dr in enumerate(drafts):
        if dr.pole is not None:  # the pole is drawn but is not part of the object's box
            px, ptop, pbot = dr.pole
            pw = max(1, round_px((dr.extent[2] - dr.extent[0]) * 0.12))
            canvas.rectangle(pil_box((px - pw / 2, ptop, px + pw / 2, pbot)), fill=(110, 110, 115))
        mask = Image.new("L", (w, h))
        pen = Pen(canvas, ImageDraw.Draw(mask), dr.extent, dr.facing)
        col = COLOURS[dr.colour] if dr.colour else (128, 128, 128)
        PAINTERS[dr.kind](pen, col, dr)
        m = np.asarray(mask) > 0
        own[i] = int(m.sum())
        label[m] = i
        if own[i] == 0:
            boxes.append(None)
            continue
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        boxes.append((int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1))
    visible = np.bincount((label.ravel() + 1).astype(np.int64), minlength=len(drafts) + 1)[1:]

    _weather(rng, img, road, cond, drafts, label)

    objects = []
    for i, dr in enumerate(drafts):
        b = boxes[i]
        if dr.distractor or b is None or visible[i] == 0:
            continue
        truncated = b[0] <= 0 or b[1] <= 0 or b[2] >= w or b[3] >= h
        ex = dr.extent
        ext_area = (ex[2] - ex[0]) * (ex[3] - ex[1])
        inside = (min(ex[2], w) - max(ex[0], 0)) * (min(ex[3], h) - max(ex[1], 0))
        objects.append(
            SceneObject(
                kind=dr.kind,
                bbox=(float(b[0]), float(b[1]), float(b[2]), float(b[3])),
                extent=tuple(round(v, 3) for v in ex),  # type: ignore[arg-type]
                depth=round(dr.depth, 3),
                colour=dr.colour,
                occlusion=round(1.0 - int(visible[i]) / int(own[i]), 4),
                truncated=bool(truncated),
                truncation=round(1.0 - inside / ext_area, 4) if truncated else 0.0,
                size=round((b[2] - b[0]) * (b[3] - b[1]) / (w * h), 6),
                pixels=int(own[i]),
                light=dr.light,
                facing=dr.facing,
            )
        )
    return Scene(img, objects, cond, road.horizon, lanes)


def _weather(
    rng, img: Image.Image, road: Road, cond: Conditions, drafts: list[_Draft], label: np.ndarray
) -> None:
    w, h = img.size
    if cond.rain:
        d = ImageDraw.Draw(img)
        for _ in range(int(rng.integers(60, 120))):
            x, y = _u(rng, -20, w), _u(rng, 0, h)
            ln = _u(rng, 4, 10)
            d.line([(x, y), (x + ln * 0.35, y + ln)], fill=(200, 200, 210), width=1)
    arr = np.asarray(img).astype(np.int32)
    if cond.fog > 0:
        # fog thickens towards the horizon: share f per row, in 1/256 steps
        ys = np.arange(h, dtype=np.float64)
        t = np.clip((ys - road.horizon) / (h - road.horizon), 0.0, 1.0)
        f = np.floor(cond.fog * (1.0 - 0.6 * t) * 256.0 + 0.5).astype(np.int32)[:, None, None]
        arr = (arr * (256 - f) + 205 * f) // 256
    if cond.timeofday != "day":
        k, tint = (80, (0, 0, 18)) if cond.night else (170, (20, 6, 0))
        arr = arr * k // 256 + np.array(tint, dtype=np.int32)
    if cond.rain:
        arr = arr * 225 // 256
    out = Image.fromarray(np.clip(arr, 0, 255).astype(np.uint8), "RGB")
    if cond.timeofday != "day":
        paint_lights(out, drafts, label)
    img.paste(out)


__all__ = [
    "COLOURS",
    "DISTRACTORS",
    "DRIVING_MIX",
    "KINDS",
    "SPECS",
    "Conditions",
    "Scene",
    "SceneObject",
    "sample_conditions",
    "scene",
]
