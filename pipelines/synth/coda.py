"""CODA: COCO-style annotations.json + images/ (integer xywh, corner cases)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipelines.synth.common import (
    CODES,
    corrupt,
    jpeg_bytes,
    json_bytes,
    latent_row,
    pick_noisy,
    render,
    rng_for,
    write_bytes,
)
from pipelines.synth.scene import scene

CODA_CATS = [  # (id, name, supercategory) as confirmed in formats.md; 29 keeps the source's spelling
    (1, "pedestrian", "pedestrian"),
    (2, "cyclist", "cyclist"),
    (3, "car", "vehicle"),
    (4, "truck", "vehicle"),
    (5, "tram", "vehicle"),
    (6, "tricycle", "vehicle"),
    (7, "bus", "vehicle"),
    (8, "bicycle", "vehicle"),
    (9, "moped", "vehicle"),
    (10, "motorcycle", "vehicle"),
    (11, "stroller", "vehicle"),
    (13, "cart", "vehicle"),
    (15, "construction_vehicle", "vehicle"),
    (17, "dog", "animal"),
    (19, "barrier", "traffic_facility"),
    (20, "bollard", "traffic_facility"),
    (22, "sentry_box", "traffic_facility"),
    (24, "traffic_cone", "traffic_facility"),
    (25, "traffic_island", "traffic_facility"),
    (26, "traffic_light", "traffic_facility"),
    (27, "traffic_sign", "traffic_facility"),
    (28, "debris", "obstruction"),
    (29, "suitcace", "obstruction"),
    (30, "dustbin", "obstruction"),
    (31, "concrete_block", "obstruction"),
    (32, "machinery", "obstruction"),
    (38, "garbage", "obstruction"),
    (40, "plastic_bag", "obstruction"),
    (41, "stone", "obstruction"),
    (43, "misc", "misc"),
]
CODA_OF_KIND = {
    "pedestrian": 1,
    "cyclist": 2,
    "car": 3,
    "truck": 4,
    "bus": 7,
    "bicycle": 8,
    "motorcycle": 10,
    "stroller": 11,
    "dog": 17,
    "barrier": 19,
    "traffic_cone": 24,
    "traffic_light": 26,
    "sign_mandatory": 27,
    "sign_prohibitory": 27,
    "sign_warning": 27,
    "debris": 28,
    "suitcase": 29,
}
CODA_COMMON = ("pedestrian", "cyclist", "car", "truck", "bus")
CODA_CORNER = ("stroller", "dog", "barrier", "traffic_cone", "debris", "suitcase", "motorcycle", "bicycle")
CODA_MIX = {
    "car": 3.0,
    "pedestrian": 2.0,
    "truck": 1.0,
    "bus": 0.6,
    "cyclist": 0.8,
    "traffic_light": 0.5,
    "sign_warning": 0.4,
    "sign_prohibitory": 0.3,
    **{k: 0.7 for k in CODA_CORNER},
}
CODA_SIZES = ((320, 180),) * 5 + ((321, 180), (339, 180), (240, 180))  # 1280/1281/1355/958 x 720, scaled


def build_coda(
    out: Path, seed: int, n_images: int, *, split: str = "val", code: int | None = None, noise: float = 0.0
) -> list[dict[str, Any]]:
    """CODA's layout under ``coda/<split>`` (the real release has only ``val``; the reproduction
    benchmark also writes ``train`` and ``test``, each from its own ``code``). ``noise``: share of
    the plain (trap-free) boxes corrupted, as in the other train splits."""
    root = out / "coda" / split
    code = CODES["coda"] if code is None else code

    def make(rng, i):
        w, h = CODA_SIZES[int(rng.integers(len(CODA_SIZES)))]
        need = (CODA_CORNER[int(rng.integers(len(CODA_CORNER)))],)
        scale = {"debris": 0.3} if i % 10 == 3 else None  # far, tiny debris: the real data's <4 px boxes
        return scene(
            rng,
            w,
            h,
            mix=CODA_MIX,
            n_objects=(2, 8),
            require=need + (("debris",) if scale else ()),
            scale=scale,
        )

    scenes = render(seed, code, n_images, make)
    name_of = {cid: n for cid, n, _ in CODA_CATS}
    cid_of = {n: cid for cid, n, _ in CODA_CATS}
    images, anns, rows = [], [], []
    ann_id = 0
    trap_rng = rng_for(seed, code, 1_000_000)
    bug_done = past_done = False
    n_objects = sum(len(sc.objects) for sc in scenes)
    noisy = pick_noisy(rng_for(seed, code, 1_000_003), n_objects, noise) if noise else set()
    nrng = rng_for(seed, code, 1_000_004)
    for i, sc in enumerate(scenes):
        fn = f"{i + 1:04d}.jpg"
        write_bytes(root / "images" / fn, jpeg_bytes(sc.image))
        images.append(_image(i + 1, fn, sc))
        for o in sc.objects:
            ann_id += 1
            x1, y1, x2, y2 = (int(v) for v in o.bbox)
            bw, bh = x2 - x1, y2 - y1
            trap = None
            if not bug_done and not o.truncated and bh >= 8 and sc.width - y1 > 2 * (sc.height - y1) + 4:
                # the known CODA bug: y + h close to the image *width*; most of the box is outside
                bh, trap, bug_done = sc.width - y1, "height_past_image", True
            elif not past_done and not o.truncated and sc.width - x2 <= 40 and bw >= 10:
                bw, trap, past_done = sc.width + 4 - x1, "past_border", True  # crosses by 4 px: clipped
            elif min(bw, bh) < 4:
                trap = "tiny"
            crowd: Any = 0 if trap_rng.random() < 0.8 else False  # the boolean false appears in the source
            cid = orig_cid = CODA_OF_KIND[o.kind]
            kind = None
            if ann_id - 1 in noisy and trap is None:
                box, name, kind = corrupt(
                    nrng, (x1, y1, x1 + bw, y1 + bh), name_of[cid], list(cid_of), sc.width, sc.height
                )
                x1, y1 = int(round(box[0])), int(round(box[1]))
                bw, bh = int(round(box[2])) - x1, int(round(box[3])) - y1
                cid = cid_of[name]
            anns.append(
                {
                    "id": ann_id,
                    "image_id": i + 1,
                    "category_id": cid,
                    "bbox": [x1, y1, bw, bh],
                    "area": bw * bh,
                    "iscrowd": crowd,
                    "corner_case": o.kind not in CODA_COMMON,
                }
            )
            rows.append(
                latent_row(
                    "coda",
                    split,
                    f"coda/{split}/images/{fn}",
                    fn,
                    sc,
                    o,
                    str(ann_id),
                    name_of[cid],
                    [x1, y1, x1 + bw, y1 + bh],
                    orig_category=name_of[orig_cid],
                    noise=kind,
                    trap=trap,
                )
            )
    coco = {
        "images": images,
        "annotations": anns,
        "categories": [{"id": cid, "name": n, "supercategory": sup} for cid, n, sup in CODA_CATS],
    }
    write_bytes(root / "annotations.json", json_bytes(coco))
    return rows


def _image(image_id: int, file_name: str, sc) -> dict[str, Any]:
    """An ``images`` entry: CODA's own period and weather keys."""
    c = sc.conditions
    weather = "rainy" if c.rain else ("cloudy" if c.fog > 0 else "sunny")
    return {
        "id": image_id,
        "file_name": file_name,
        "width": sc.width,
        "height": sc.height,
        "period": "night" if c.night else "day",
        "weather": weather,
    }
