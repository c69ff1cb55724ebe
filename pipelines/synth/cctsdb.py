"""CCTSDB 2021: VOC XML (1-based, inclusive) + PNG images."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

from pipelines.synth.common import (
    CODES,
    Box,
    corrupt,
    latent_row,
    pick_noisy,
    png_bytes,
    render,
    rng_for,
    write_bytes,
)
from pipelines.synth.scene import scene

CCTSDB_MIX = {
    "sign_mandatory": 2.0,
    "sign_prohibitory": 2.0,
    "sign_warning": 2.0,
    "car": 1.5,
    "pedestrian": 0.8,
    "truck": 0.4,
}
CCTSDB_OF_KIND = {"sign_mandatory": "mandatory", "sign_prohibitory": "prohibitory", "sign_warning": "warning"}
CCTSDB_SCALE = {"sign_mandatory": 1.8, "sign_prohibitory": 1.8, "sign_warning": 1.8}


def build_cctsdb(out: Path, seed: int, n_images: int, noise: float) -> list[dict[str, Any]]:
    root = out / "cctsdb"
    code = CODES["cctsdb"]
    scenes = render(
        seed,
        code,
        n_images,
        lambda rng, i: scene(
            rng,
            mix=CCTSDB_MIX,
            n_objects=(2, 7),
            require=(sorted(CCTSDB_OF_KIND)[i % 3],),
            scale=CCTSDB_SCALE,
        ),
    )
    keys = [
        (i, j) for i, sc in enumerate(scenes) for j, o in enumerate(sc.objects) if o.kind in CCTSDB_OF_KIND
    ]
    noisy = {keys[q] for q in pick_noisy(rng_for(seed, code, 1_000_003), len(keys), noise)}
    nrng = rng_for(seed, code, 1_000_004)
    vocab = ("mandatory", "prohibitory", "warning")
    rows: list[dict[str, Any]] = []
    spelled = {"misspelt": False, "case": False}
    for i, sc in enumerate(scenes):
        stem = f"{i:05d}"
        write_bytes(root / "images" / f"{stem}.png", png_bytes(sc.image))
        objs = []
        for j, o in enumerate(sc.objects):
            if o.kind not in CCTSDB_OF_KIND:
                continue
            name = CCTSDB_OF_KIND[o.kind]
            orig = name
            box: Box = o.bbox
            kind = None
            if (i, j) in noisy:
                box, name, kind = corrupt(nrng, box, name, vocab, sc.width, sc.height)
                box = tuple(float(math.floor(v + 0.5)) for v in box)  # type: ignore[assignment]
            trap = None
            if kind is not None:
                pass  # traps go on clean labels only, so each row shows one thing
            elif name == "mandatory" and not spelled["misspelt"]:
                name = orig = "mandatoty"  # a misspelling found in third-party copies
                spelled["misspelt"], trap = True, "misspelt"
            elif name == "warning" and not spelled["case"]:
                name = orig = "Warning "  # class names need lower-casing and stripping
                spelled["case"], trap = True, "case_space"
            xmin, ymin, xmax, ymax = int(box[0]) + 1, int(box[1]) + 1, int(box[2]), int(box[3])
            objs.append((name, o.truncated, xmin, ymin, xmax, ymax))
            rows.append(
                latent_row(
                    "cctsdb",
                    "train",
                    f"cctsdb/images/{stem}.png",
                    f"{stem}.png",
                    sc,
                    o,
                    f"{stem}.xml#{len(objs) - 1}",
                    name,
                    [xmin - 1, ymin - 1, xmax, ymax],
                    orig_category=orig,
                    noise=kind,
                    trap=trap,
                )
            )
        write_bytes(root / "XML" / f"{stem}.xml", _voc(f"{stem}.png", sc.width, sc.height, objs))
    return rows


def _voc(filename: str, w: int, h: int, objs) -> bytes:
    parts = [
        "<annotation>",
        "\t<folder>images</folder>",
        f"\t<filename>{escape(filename)}</filename>",
        f"\t<size>\n\t\t<width>{w}</width>\n\t\t<height>{h}</height>\n\t\t<depth>3</depth>\n\t</size>",
        "\t<segmented>0</segmented>",
    ]
    for name, trunc, x1, y1, x2, y2 in objs:
        parts.append(
            f"\t<object>\n\t\t<name>{escape(name)}</name>\n\t\t<pose>Unspecified</pose>\n"
            f"\t\t<truncated>{int(trunc)}</truncated>\n\t\t<difficult>0</difficult>\n"
            f"\t\t<bndbox>\n\t\t\t<xmin>{x1}</xmin>\n\t\t\t<ymin>{y1}</ymin>\n"
            f"\t\t\t<xmax>{x2}</xmax>\n\t\t\t<ymax>{y2}</ymax>\n\t\t</bndbox>\n\t</object>"
        )
    parts.append("</annotation>\n")
    return "\n".join(parts).encode()
