"""The object painters of a synthetic frame: one function per kind, drawing in the kind's own extent.

``Pen`` draws in coordinates relative to an object's extent (0..1 each way, mirrored when it faces
left) and paints the object's mask with the same call; ``PAINTERS`` maps a kind to its painter and
``paint_lights`` adds the lit lamps where their object is visible. pipelines/synth/scene.py lays the
frame out and calls them far to near.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

if TYPE_CHECKING:
    from pipelines.synth.scene import _Draft

Box = tuple[float, float, float, float]

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 30),
    "blue": (30, 70, 200),
    "white": (235, 235, 235),
    "black": (28, 28, 32),
    "silver": (170, 174, 180),
    "gray": (120, 122, 128),
    "green": (30, 140, 60),
    "yellow": (235, 200, 30),
    "orange": (235, 120, 20),
    "brown": (125, 80, 40),
    "purple": (120, 50, 150),
    "pink": (230, 120, 170),
}
LIGHT_STATES = ("red", "yellow", "green")  # a traffic light's lamps, top to bottom
GLASS = (70, 90, 115)
TYRE = (20, 20, 20)
HUB = (150, 150, 150)
SKIN = ((230, 190, 150), (200, 150, 110), (150, 100, 70), (110, 75, 50))
PANTS = ((40, 45, 70), (30, 30, 30), (90, 80, 60))


# ----------------------------------------------------------------------------------------------
# drawing primitives: one call paints the canvas and (for parts of the object) its mask


def round_px(v: float) -> int:
    return math.floor(v + 0.5)


def pil_box(b: Box) -> tuple[int, int, int, int]:
    # exclusive float box -> PIL's inclusive integer box, never inverted
    x0, y0 = round_px(b[0]), round_px(b[1])
    return x0, y0, max(x0, round_px(b[2]) - 1), max(y0, round_px(b[3]) - 1)


class Pen:
    """Draws in coordinates relative to an extent (0..1 each way), mirrored when ``facing`` is -1."""

    def __init__(
        self, canvas: ImageDraw.ImageDraw, mask: ImageDraw.ImageDraw | None, extent: Box, facing: int = 1
    ):
        self.c, self.m, self.e, self.flip = canvas, mask, extent, facing < 0

    def _x(self, t: float) -> float:
        x1, _, x2, _ = self.e
        return x2 - t * (x2 - x1) if self.flip else x1 + t * (x2 - x1)

    def _y(self, t: float) -> float:
        return self.e[1] + t * (self.e[3] - self.e[1])

    def box(self, a: float, b: float, c: float, d: float) -> Box:
        xa, xb = sorted((self._x(a), self._x(c)))
        return xa, self._y(b), xb, self._y(d)

    def pts(self, rel: Sequence[tuple[float, float]]) -> list[tuple[int, int]]:
        return [(round_px(self._x(a)), round_px(self._y(b))) for a, b in rel]

    def lw(self, share: float) -> int:
        return max(1, round_px(share * (self.e[3] - self.e[1])))

    def rect(self, rel: Box, fill, part: bool = True) -> None:
        r = pil_box(self.box(*rel))
        self.c.rectangle(r, fill=fill)
        if part and self.m is not None:
            self.m.rectangle(r, fill=255)

    def ellipse(self, rel: Box, fill=None, outline=None, width: int = 1, part: bool = True) -> None:
        r = pil_box(self.box(*rel))
        self.c.ellipse(r, fill=fill, outline=outline, width=width)
        if part and self.m is not None:
            self.m.ellipse(
                r,
                fill=255 if fill is not None else None,
                outline=255 if outline is not None else None,
                width=width,
            )

    def polygon(self, rel: Sequence[tuple[float, float]], fill, part: bool = True) -> None:
        p = self.pts(rel)
        self.c.polygon(p, fill=fill)
        if part and self.m is not None:
            self.m.polygon(p, fill=255)

    def line(self, rel: Sequence[tuple[float, float]], fill, width: int, part: bool = True) -> None:
        p = self.pts(rel)
        self.c.line(p, fill=fill, width=width)
        if part and self.m is not None:
            self.m.line(p, fill=255, width=width)


def _shade(rgb: tuple[int, int, int], k: int) -> tuple[int, int, int]:
    """Darken (k < 256) or lighten (k > 256) in 1/256 steps, integer only."""
    return tuple(min(255, c * k // 256) for c in rgb)  # type: ignore[return-value]


def _car(p: Pen, col, o: _Draft) -> None:
    for a in (0.12, 0.66):
        p.ellipse((a, 0.62, a + 0.22, 1.0), fill=TYRE)
    p.rect((0.0, 0.38, 1.0, 0.84), col)
    p.polygon([(0.18, 0.40), (0.32, 0.0), (0.70, 0.0), (0.86, 0.40)], col)
    p.polygon([(0.26, 0.38), (0.36, 0.09), (0.49, 0.09), (0.49, 0.38)], GLASS)
    p.polygon([(0.53, 0.38), (0.53, 0.09), (0.67, 0.09), (0.78, 0.38)], GLASS)
    for a in (0.17, 0.71):
        p.ellipse((a, 0.72, a + 0.12, 0.92), fill=HUB)
    p.rect((0.95, 0.46, 1.0, 0.56), (250, 230, 150))
    p.rect((0.0, 0.46, 0.04, 0.58), (190, 20, 20))


def _truck(p: Pen, col, o: _Draft) -> None:
    for a in (0.07, 0.28, 0.76):
        p.ellipse((a, 0.72, a + 0.16, 1.0), fill=TYRE)
    p.rect((0.0, 0.0, 0.68, 0.80), col)
    p.rect((0.02, 0.06, 0.66, 0.10), _shade(col, 200))
    p.rect((0.70, 0.26, 1.0, 0.82), (190, 40, 40) if col != COLOURS["red"] else (220, 220, 220))
    p.rect((0.80, 0.32, 0.97, 0.50), GLASS)
    p.rect((0.0, 0.78, 1.0, 0.86), (45, 45, 45))


def _bus(p: Pen, col, o: _Draft) -> None:
    for a in (0.12, 0.72):
        p.ellipse((a, 0.74, a + 0.13, 1.0), fill=TYRE)
    p.rect((0.0, 0.0, 1.0, 0.88), col)
    for i in range(6):
        a = 0.04 + i * 0.135
        p.rect((a, 0.14, a + 0.11, 0.46), GLASS)
    p.rect((0.0, 0.56, 1.0, 0.61), (245, 245, 245) if col != COLOURS["white"] else (40, 90, 200))
    p.rect((0.90, 0.14, 0.97, 0.84), (50, 55, 60))


def _pedestrian(p: Pen, col, o: _Draft) -> None:
    legs = PANTS[o.variant % len(PANTS)]
    p.rect((0.18, 0.56, 0.45, 1.0), legs)
    p.rect((0.55, 0.56, 0.82, 1.0), legs)
    p.rect((0.08, 0.17, 0.92, 0.60), col)
    p.ellipse((0.24, 0.0, 0.76, 0.19), fill=SKIN[o.variant % len(SKIN)])


def _bike(p: Pen, col, top: float) -> None:
    w = p.lw(0.06)
    r = 1.0 - top
    p.ellipse((0.0, 1.0 - r * 0.6, 0.40, 1.0), outline=TYRE, width=w)
    p.ellipse((0.60, 1.0 - r * 0.6, 1.0, 1.0), outline=TYRE, width=w)
    yh = 1.0 - r * 0.3
    p.line([(0.20, yh), (0.45, yh), (0.80, yh)], col, w)
    p.line([(0.20, yh), (0.38, top + r * 0.25), (0.45, yh)], col, w)
    p.line([(0.80, yh), (0.72, top)], col, w)


def _cyclist(p: Pen, col, o: _Draft) -> None:
    bike = ("black", "red", "blue", "silver")[o.variant % 4]
    _bike(p, COLOURS[bike], 0.45)
    p.line([(0.48, 0.55), (0.52, 0.82)], PANTS[0], p.lw(0.07))
    p.polygon([(0.32, 0.18), (0.54, 0.18), (0.60, 0.56), (0.38, 0.56)], col)
    p.ellipse((0.36, 0.0, 0.58, 0.20), fill=SKIN[o.variant % len(SKIN)])


def _bicycle(p: Pen, col, o: _Draft) -> None:
    _bike(p, col, 0.0)
    p.rect((0.30, 0.18, 0.48, 0.28), (30, 30, 30))


def _motorcycle(p: Pen, col, o: _Draft) -> None:
    p.ellipse((0.0, 0.50, 0.36, 1.0), fill=TYRE)
    p.ellipse((0.64, 0.50, 1.0, 1.0), fill=TYRE)
    p.polygon([(0.18, 0.40), (0.78, 0.30), (0.84, 0.68), (0.24, 0.72)], col)
    p.rect((0.28, 0.26, 0.56, 0.38), (25, 25, 25))
    p.line([(0.76, 0.32), (0.86, 0.0)], (60, 60, 60), p.lw(0.07))


def _cone(p: Pen, col, o: _Draft) -> None:
    p.polygon([(0.5, 0.0), (0.92, 0.88), (0.08, 0.88)], (240, 110, 20))
    p.polygon([(0.33, 0.36), (0.67, 0.36), (0.76, 0.55), (0.24, 0.55)], (245, 245, 245))
    p.rect((0.0, 0.84, 1.0, 1.0), (190, 80, 10))


def _traffic_light(p: Pen, col, o: _Draft) -> None:
    p.rect((0.0, 0.0, 1.0, 1.0), (30, 30, 30))
    for i, state in enumerate(LIGHT_STATES):
        lit = {"red": (255, 40, 30), "yellow": (255, 200, 0), "green": (40, 230, 90)}[state]
        b = 0.04 + i * 0.32
        p.ellipse((0.14, b, 0.86, b + 0.27), fill=lit if o.light == state else (70, 70, 70))


def _mandatory(p: Pen, col, o: _Draft) -> None:
    p.ellipse((0.0, 0.0, 1.0, 1.0), fill=(20, 70, 200))
    p.polygon(
        [(0.5, 0.16), (0.78, 0.46), (0.60, 0.46), (0.60, 0.82), (0.40, 0.82), (0.40, 0.46), (0.22, 0.46)],
        (250, 250, 250),
    )


def _prohibitory(p: Pen, col, o: _Draft) -> None:
    p.ellipse((0.0, 0.0, 1.0, 1.0), fill=(250, 250, 250), outline=(210, 20, 30), width=p.lw(0.14))
    p.rect((0.30, 0.44, 0.70, 0.56), (20, 20, 20))


def _warning(p: Pen, col, o: _Draft) -> None:
    p.polygon([(0.5, 0.0), (1.0, 1.0), (0.0, 1.0)], (20, 20, 20))
    p.polygon([(0.5, 0.17), (0.87, 0.92), (0.13, 0.92)], (250, 205, 20))
    p.rect((0.46, 0.38, 0.54, 0.70), (20, 20, 20))
    p.rect((0.46, 0.76, 0.54, 0.85), (20, 20, 20))


def _debris(p: Pen, col, o: _Draft) -> None:
    j = o.jitter
    p.polygon(
        [
            (0.0, 0.75),
            (0.12, 0.35 * j[0]),
            (0.45, 0.1 * j[1]),
            (0.7, 0.3 * j[2]),
            (1.0, 0.55),
            (0.85, 1.0),
            (0.2, 1.0),
        ],
        col,
    )
    p.polygon([(0.3, 0.5), (0.5, 0.35), (0.6, 0.7)], _shade(col, 170))


def _stroller(p: Pen, col, o: _Draft) -> None:
    p.ellipse((0.1, 0.78, 0.32, 1.0), fill=TYRE)
    p.ellipse((0.60, 0.78, 0.82, 1.0), fill=TYRE)
    p.line([(0.78, 0.40), (1.0, 0.06)], (40, 40, 40), p.lw(0.06))
    p.rect((0.10, 0.32, 0.86, 0.74), _shade(col, 190))
    p.ellipse((0.06, 0.0, 0.72, 0.62), fill=col)


def _dog(p: Pen, col, o: _Draft) -> None:
    for a in (0.20, 0.34, 0.58, 0.70):
        p.rect((a, 0.55, a + 0.09, 1.0), _shade(col, 200))
    p.line([(0.18, 0.40), (0.0, 0.12)], col, p.lw(0.08))
    p.ellipse((0.14, 0.25, 0.80, 0.66), fill=col)
    p.ellipse((0.70, 0.04, 1.0, 0.40), fill=col)
    p.ellipse((0.84, 0.12, 0.92, 0.22), fill=(15, 15, 15))


def _barrier(p: Pen, col, o: _Draft) -> None:
    for a in (0.08, 0.84):
        p.rect((a, 0.35, a + 0.08, 1.0), (110, 110, 110))
    p.rect((0.0, 0.0, 1.0, 0.45), (245, 245, 245))
    for i in range(5):
        a = i * 0.2
        p.polygon([(a, 0.45), (a + 0.08, 0.0), (a + 0.16, 0.0), (a + 0.08, 0.45)], (215, 25, 25))


def _suitcase(p: Pen, col, o: _Draft) -> None:
    p.ellipse((0.08, 0.86, 0.26, 1.0), fill=TYRE)
    p.ellipse((0.74, 0.86, 0.92, 1.0), fill=TYRE)
    p.rect((0.30, 0.0, 0.70, 0.24), _shade(col, 150))
    p.rect((0.40, 0.06, 0.60, 0.22), (200, 200, 200) if col != COLOURS["silver"] else (90, 90, 90))
    p.rect((0.0, 0.20, 1.0, 0.92), col)
    p.rect((0.10, 0.30, 0.14, 0.84), _shade(col, 170))


def _tree(p: Pen, col, o: _Draft) -> None:
    p.rect((0.42, 0.55, 0.58, 1.0), (95, 65, 35))
    p.ellipse((0.0, 0.0, 1.0, 0.66), fill=(40, 105 + 10 * (o.variant % 3), 45))


def _lamp(p: Pen, col, o: _Draft) -> None:
    p.rect((0.42, 0.05, 0.58, 1.0), (105, 105, 110))
    p.rect((0.0, 0.0, 1.0, 0.05), (105, 105, 110))
    p.rect((0.0, 0.05, 0.3, 0.09), (230, 230, 200))


def _bush(p: Pen, col, o: _Draft) -> None:
    p.ellipse((0.0, 0.0, 1.0, 1.0), fill=(55, 95, 50))


def _billboard(p: Pen, col, o: _Draft) -> None:
    for a in (0.2, 0.72):
        p.rect((a, 0.5, a + 0.08, 1.0), (90, 90, 90))
    p.rect((0.0, 0.0, 1.0, 0.55), (200 - 20 * (o.variant % 4), 190, 150 + 25 * (o.variant % 3)))
    p.rect((0.1, 0.15, 0.7, 0.25), (80, 40, 40 + 40 * (o.variant % 4)))


PAINTERS: dict[str, Callable[[Pen, tuple[int, int, int], _Draft], None]] = {
    "car": _car,
    "truck": _truck,
    "bus": _bus,
    "pedestrian": _pedestrian,
    "cyclist": _cyclist,
    "bicycle": _bicycle,
    "motorcycle": _motorcycle,
    "traffic_cone": _cone,
    "traffic_light": _traffic_light,
    "sign_mandatory": _mandatory,
    "sign_prohibitory": _prohibitory,
    "sign_warning": _warning,
    "debris": _debris,
    "stroller": _stroller,
    "dog": _dog,
    "barrier": _barrier,
    "suitcase": _suitcase,
    "tree": _tree,
    "lamp": _lamp,
    "bush": _bush,
    "billboard": _billboard,
}


def paint_lights(img: Image.Image, drafts: list[_Draft], label: np.ndarray) -> None:
    """Head/tail lights and lit signal lamps, painted only where the object itself is visible."""
    w, h = img.size
    layer = Image.new("RGB", (w, h))
    owner = Image.new("I", (w, h))  # 32-bit: any number of objects
    ld, od = ImageDraw.Draw(layer), ImageDraw.Draw(owner)
    painted = False
    for i, dr in enumerate(drafts):
        pen = Pen(ld, None, dr.extent, dr.facing)
        spots = []
        if dr.kind in ("car", "truck", "bus", "motorcycle"):
            spots = [((0.93, 0.44, 1.0, 0.58), (255, 245, 190)), ((0.0, 0.44, 0.05, 0.58), (255, 50, 40))]
        elif dr.kind == "traffic_light" and dr.light:
            b = 0.04 + LIGHT_STATES.index(dr.light) * 0.32
            lit = {"red": (255, 40, 30), "yellow": (255, 200, 0), "green": (40, 230, 90)}[dr.light]
            spots = [((0.14, b, 0.86, b + 0.27), lit)]
        for rel, rgb in spots:
            r = pil_box(pen.box(*rel))
            ld.ellipse(r, fill=rgb)
            od.ellipse(r, fill=i + 1)
            painted = True
    if not painted:
        return
    own = np.asarray(owner).astype(np.int32) - 1
    show = (own >= 0) & (own == label)
    base = np.asarray(img).copy()
    base[show] = np.asarray(layer)[show]
    img.paste(Image.fromarray(base, "RGB"))
