"""Writers: synthetic scenes -> each publisher's own file format (see shared docs/formats.md).

Each ``build_*`` renders its scenes, decides label noise, writes the dataset's files under a root
folder and returns latent rows (one per written object; ``LATENT`` is their schema). Every image
gets its own generator (``rng_for(seed, dataset code, index)``), so a dataset's first images do not
change when its size does.

Coordinate conventions written (and recorded, converted back to xyxy exclusive, in ``latent.bbox``):
COCO/CODA/refer ``bbox`` xywh (CODA integers, refer floats); BDD ``box2d`` x1,y1,x2,y2 floats with
x2/y2 the exclusive edge; CCTSDB VOC 1-based inclusive (xmin = x1 + 1, xmax = x2); VLM-R1 integer
[x1, y1, x2, y2]; lmms bbox xywh floats.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import pickle
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from pipelines.synth.refexp import Expression, accent, describe
from pipelines.synth.scene import KINDS, Conditions, Scene, SceneObject, sample_conditions, scene

Box = tuple[float, float, float, float]

CODES = {"refer": 1, "coda": 2, "bdd_train": 3, "bdd_val": 4, "cctsdb": 5}
# the reproduction benchmark's extra splits (pipelines/benchmark.py): their own image generators
BENCH_CODES = {"coda_train": 6, "coda_test": 7, "bdd_test": 8}
NOISE_KINDS = ("shift", "rescale", "swap")


def rng_for(seed: int, *keys: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, *keys])))


LATENT = pa.schema(
    [
        ("dataset", pa.string()),
        ("split", pa.string()),  # refer: the unc (refcoco/+) or umd (refcocog) split
        ("split_alt", pa.string()),  # refer: the google split (null where there is none)
        ("image", pa.string()),  # path relative to the sample root
        ("file_name", pa.string()),  # as the annotation file names it
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("source_id", pa.string()),  # the object's id as it appears in the format
        ("kind", pa.string()),  # what was drawn (synth vocabulary)
        ("category", pa.string()),  # as written in the file (after label noise, raw spelling)
        ("orig_category", pa.string()),  # as it would be written without label noise
        ("bbox", pa.list_(pa.float64(), 4)),  # as written, converted to xyxy exclusive pixels
        ("orig_bbox", pa.list_(pa.float64(), 4)),  # the true box of the drawn pixels
        ("corrupted", pa.bool_()),
        ("noise", pa.string()),  # shift | rescale | swap
        ("trap", pa.string()),  # a deliberate source-format pitfall on this record (see formats.md)
        ("size", pa.float64()),  # true box area / image area
        ("occlusion", pa.float64()),
        ("truncated", pa.bool_()),
        ("truncation", pa.float64()),
        ("depth", pa.float64()),
        ("colour", pa.string()),
        ("night", pa.bool_()),
        ("timeofday", pa.string()),
        ("fog", pa.float64()),
        ("rain", pa.bool_()),
        ("clutter", pa.int32()),
        ("ref_id", pa.int64()),
        ("sent_ids", pa.list_(pa.int64())),
        ("expressions", pa.list_(pa.string())),
        ("expr_complexity", pa.list_(pa.int32())),
    ]
)


# ----------------------------------------------------------------------------------------------
# shared helpers


def _bytes_jpeg(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=88, subsampling=2, optimize=False, progressive=False)
    return buf.getvalue()


def _bytes_png(img: Image.Image) -> bytes:
    """An RGB PNG whose IDAT holds *stored* deflate blocks.

    zlib and zlib-ng (which Pillow wheels bundle) do not promise the same compressed bytes across
    versions or even CPUs, so no compressor is used: the bytes then depend only on the pixels.
    """
    arr = np.asarray(img.convert("RGB"), dtype=np.uint8)
    h, w = arr.shape[:2]
    raw = np.zeros((h, 1 + 3 * w), dtype=np.uint8)  # filter byte 0 (None) per row
    raw[:, 1:] = arr.reshape(h, 3 * w)
    data = raw.tobytes()
    z = bytearray(b"\x78\x01")  # zlib header: deflate, 32K window, no dictionary
    for i in range(0, len(data), 65535):
        block = data[i : i + 65535]
        z += (
            bytes([int(i + 65535 >= len(data))]) + struct.pack("<HH", len(block), len(block) ^ 0xFFFF) + block
        )
    z += struct.pack(">I", zlib.adler32(data))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", bytes(z)) + chunk(b"IEND", b"")


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _json(obj: Any, indent: int | None = None) -> bytes:
    # fixed key order comes from construction; ensure_ascii=False keeps the non-ASCII sentences UTF-8
    return json.dumps(
        obj, ensure_ascii=False, indent=indent, separators=(",", ":") if indent is None else None
    ).encode()


def _pickle(obj: Any) -> bytes:
    """Protocol 2 (what the refer toolkit's files use) with no memo, so bytes depend only on values."""
    buf = io.BytesIO()
    p = pickle.Pickler(buf, protocol=2)
    p.fast = True  # no memo: equal strings are written out each time, whatever object identity says
    p.dump(obj)
    return buf.getvalue()


def _xyxy(b: Sequence[float]) -> list[float]:
    return [float(v) for v in b]


def _jitter_box(rng: np.random.Generator, b: Box, w: int, h: int, amount: float, ndigits: int) -> Box:
    """Annotator imprecision on inner edges; edges on the border stay exactly on it."""
    lim = (w, h, w, h)
    out = []
    for k, v in enumerate(b):
        if (k < 2 and v <= 0) or (k >= 2 and v >= lim[k]):
            out.append(float(v))
        else:
            out.append(round(min(lim[k], max(0.0, v + amount * (2 * float(rng.random()) - 1))), ndigits))
    return out[0], out[1], out[2], out[3]


def corrupt(
    rng: np.random.Generator, box: Box, category: str, vocab: Sequence[str], w: int, h: int
) -> tuple[Box, str, str]:
    """One label-noise event: (box, category, kind) with kind shift | rescale | swap.

    shift moves the box by 30-60% of its size (kept inside the image); rescale scales it around its
    centre by 0.5-0.7 or 1.4-1.8 (clipped); swap replaces the category by another of ``vocab``.
    """
    kind = NOISE_KINDS[int(rng.integers(3))]
    x1, y1, x2, y2 = box
    bw, bh = x2 - x1, y2 - y1
    others = [c for c in vocab if c != category]
    if kind == "swap" and not others:
        kind = "shift"
    if kind == "swap":
        return box, others[int(rng.integers(len(others)))], kind
    if kind == "shift":
        dx = bw * (0.3 + 0.3 * float(rng.random())) * (1 if rng.random() < 0.5 else -1)
        dy = bh * (0.3 + 0.3 * float(rng.random())) * (1 if rng.random() < 0.5 else -1)
        if rng.random() < 0.5:
            dy = 0.0 if rng.random() < 0.5 else dy
        nx1 = min(max(0.0, x1 + dx), w - bw)
        ny1 = min(max(0.0, y1 + dy), h - bh)
        return (nx1, ny1, nx1 + bw, ny1 + bh), category, kind
    f = (0.5 + 0.2 * float(rng.random())) if rng.random() < 0.5 else (1.4 + 0.4 * float(rng.random()))
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    nb = (
        max(0.0, cx - bw * f / 2),
        max(0.0, cy - bh * f / 2),
        min(float(w), cx + bw * f / 2),
        min(float(h), cy + bh * f / 2),
    )
    return nb, category, kind


def pick_noisy(rng: np.random.Generator, n: int, share: float) -> set[int]:
    """Exactly round(share * n) of n items, chosen at random."""
    k = min(n, int(math.floor(share * n + 0.5)))
    if k <= 0:
        return set()
    return {int(i) for i in rng.choice(n, size=k, replace=False)}


def _row(
    dataset: str,
    split: str,
    image: str,
    file_name: str,
    sc: Scene,
    o: SceneObject,
    source_id: str,
    category: str,
    bbox: Sequence[float],
    *,
    orig_category: str | None = None,
    noise: str | None = None,
    trap: str | None = None,
    split_alt: str | None = None,
    ref_id: int | None = None,
    exprs: Sequence[tuple[int, str, int]] = (),
) -> dict[str, Any]:
    c = sc.conditions
    return {
        "dataset": dataset,
        "split": split,
        "split_alt": split_alt,
        "image": image,
        "file_name": file_name,
        "width": sc.width,
        "height": sc.height,
        "source_id": source_id,
        "kind": o.kind,
        "category": category,
        "orig_category": orig_category if orig_category is not None else category,
        "bbox": _xyxy(bbox),
        "orig_bbox": _xyxy(o.bbox),
        "corrupted": noise is not None,
        "noise": noise,
        "trap": trap,
        "size": o.size,
        "occlusion": o.occlusion,
        "truncated": o.truncated,
        "truncation": o.truncation,
        "depth": o.depth,
        "colour": o.colour if o.kind != "traffic_light" else o.light,
        "night": c.night,
        "timeofday": c.timeofday,
        "fog": c.fog,
        "rain": c.rain,
        "clutter": c.clutter,
        "ref_id": ref_id,
        "sent_ids": [e[0] for e in exprs],
        "expressions": [e[1] for e in exprs],
        "expr_complexity": [e[2] for e in exprs],
    }


@dataclass
class _Shot:
    """One rendered image and the objects the format annotates (index into scene.objects)."""

    index: int
    scene: Scene
    file_name: str
    annotated: list[int]


def _render(seed: int, code: int, n: int, make) -> list[Scene]:
    return [make(rng_for(seed, code, i), i) for i in range(n)]


# ----------------------------------------------------------------------------------------------
# RefCOCO / RefCOCO+ / RefCOCOg (refer layout) + the exchange formats built from RefCOCO val

COCO_CATS = [  # (id, name, supercategory): the COCO ids of the classes drawn, plus two never used
    (1, "person", "person"),
    (2, "bicycle", "vehicle"),
    (3, "car", "vehicle"),
    (4, "motorcycle", "vehicle"),
    (6, "bus", "vehicle"),
    (8, "truck", "vehicle"),
    (10, "traffic light", "outdoor"),
    (11, "fire hydrant", "outdoor"),
    (13, "stop sign", "outdoor"),
    (18, "dog", "animal"),
    (33, "suitcase", "accessory"),
]
COCO_OF_KIND = {
    "pedestrian": 1,
    "cyclist": 1,
    "bicycle": 2,
    "car": 3,
    "motorcycle": 4,
    "bus": 6,
    "truck": 8,
    "traffic_light": 10,
    "dog": 18,
    "suitcase": 33,
}
REFER_MIX = {
    "car": 4.0,
    "pedestrian": 3.5,
    "cyclist": 1.0,
    "truck": 1.5,
    "bus": 0.9,
    "dog": 0.8,
    "traffic_light": 0.6,
    "bicycle": 0.4,
    "motorcycle": 0.5,
    "suitcase": 0.3,
    "sign_prohibitory": 0.3,  # drawn, not a COCO class: unannotated, as in COCO
    "traffic_cone": 0.3,
}
REC_PROMPT = "<image>Please provide the bounding box coordinate of the region this sentence describes: {}."
LMMS_QUESTION = (
    "Please carefully observe the area circled in the image and come up with a caption for the area."
)


@dataclass
class _Ref:
    ref_id: int
    image_index: int
    obj: int  # index into scene.objects
    ann_id: int
    category_id: int
    sents: list[tuple[int, Expression]]


def _split_images(rng: np.random.Generator, n: int, person_score: list[int]) -> dict[str, list[str | None]]:
    """Image-level splits. Train images are shared by every dataset (so label noise on them is train
    noise everywhere); the rest are partitioned per dataset/splitBy. RefCOCO(+) testA holds images
    with people, testB images without (refs there are restricted accordingly)."""
    order = [int(i) for i in rng.permutation(n)]
    n_train = n // 2
    train = set(order[:n_train])
    rest = order[n_train:]
    out: dict[str, list[str | None]] = {}
    unc: list[str | None] = ["train" if i in train else None for i in range(n)]
    n_val = max(1, len(rest) * 2 // 5)
    tests = rest[n_val:]
    # the most person-heavy half of the test images is testA (as in RefCOCO: people vs other objects)
    by_people = sorted(tests, key=lambda i: (-person_score[i], tests.index(i)))
    n_a = (len(tests) + 1) // 2
    for i in rest[:n_val]:
        unc[i] = "val"
    for k, i in enumerate(by_people):
        unc[i] = "testA" if k < n_a else "testB"
    out["unc"] = unc
    g = [int(i) for i in rng.permutation(len(rest))]
    google: list[str | None] = ["train" if i in train else None for i in range(n)]
    for k, j in enumerate(g):
        google[rest[j]] = "val" if k < len(rest) // 2 else "test"
    out["google"] = google
    u = [int(i) for i in rng.permutation(len(rest))]
    umd: list[str | None] = ["train" if i in train else None for i in range(n)]
    for k, j in enumerate(u):
        umd[rest[j]] = "val" if k < len(rest) * 2 // 5 else "test"
    out["umd"] = umd
    out["g_google"] = ["train" if i in train else "val" for i in range(n)]  # refcocog google: no test
    return out


def build_refer(out: Path, seed: int, n_images: int, noise: float) -> list[dict[str, Any]]:
    w, h = 256, 192
    scenes = _render(
        seed,
        CODES["refer"],
        n_images,
        lambda rng, i: scene(
            rng, w, h, mix=REFER_MIX, n_objects=(3, 8), require=("pedestrian",) if i % 3 == 0 else ()
        ),
    )
    ids_rng = rng_for(seed, CODES["refer"], 1_000_000)
    image_ids = [int(v) + 1 for v in ids_rng.choice(581_929, size=n_images, replace=False)]
    ann_id = int(ids_rng.integers(100_000, 2_000_000))
    shots: list[_Shot] = []
    ann_ids: dict[tuple[int, int], int] = {}
    for i, sc in enumerate(scenes):
        fn = f"COCO_train2014_{image_ids[i]:012d}.jpg"
        annotated = [j for j, o in enumerate(sc.objects) if o.kind in COCO_OF_KIND]
        for j in annotated:
            ann_id += int(ids_rng.integers(1, 40))
            ann_ids[(i, j)] = ann_id
        shots.append(_Shot(i, sc, fn, annotated))
        _write(out / "coco" / "train2014" / fn, _bytes_jpeg(sc.image))

    # people minus other objects per image: how person-heavy it is
    person_score = [
        sum(1 if COCO_OF_KIND[s.scene.objects[j].kind] == 1 else -1 for j in s.annotated) for s in shots
    ]
    splits = _split_images(rng_for(seed, CODES["refer"], 1_000_001), n_images, person_score)

    # COCO boxes (float xywh) with annotator jitter; label noise on train images only
    box_rng = rng_for(seed, CODES["refer"], 1_000_002)
    boxes: dict[tuple[int, int], Box] = {}
    cats: dict[tuple[int, int], int] = {}
    train_keys = []
    for s in shots:
        for j in s.annotated:
            key = (s.index, j)
            boxes[key] = _jitter_box(box_rng, s.scene.objects[j].bbox, w, h, 0.45, 2)
            cats[key] = COCO_OF_KIND[s.scene.objects[j].kind]
            if splits["unc"][s.index] == "train":
                train_keys.append(key)
    noisy = pick_noisy(rng_for(seed, CODES["refer"], 1_000_003), len(train_keys), noise)
    noise_of: dict[tuple[int, int], str] = {}
    cat_name = {c: n for c, n, _ in COCO_CATS}
    cat_id = {n: c for c, n, _ in COCO_CATS}
    used = sorted({cat_name[c] for c in COCO_OF_KIND.values()})
    nrng = rng_for(seed, CODES["refer"], 1_000_004)
    for k, key in enumerate(train_keys):
        if k in noisy:
            b, cname, kind = corrupt(nrng, boxes[key], cat_name[cats[key]], used, w, h)
            boxes[key] = tuple(round(v, 2) for v in b)  # type: ignore[assignment]
            cats[key] = cat_id[cname]
            noise_of[key] = kind

    instances = {
        "info": {
            "description": "synthetic driving scenes in the refer toolkit's COCO layout",
            "version": "1.0",
        },
        "images": [
            {"id": image_ids[s.index], "file_name": s.file_name, "height": h, "width": w, "license": 1}
            for s in shots
        ],
        "licenses": [{"id": 1, "name": "CC0", "url": ""}],
        "type": "instances",
        "annotations": [],
        "categories": [{"supercategory": sup, "id": cid, "name": name} for cid, name, sup in COCO_CATS],
    }
    for s in shots:
        for j in s.annotated:
            x1, y1, x2, y2 = boxes[(s.index, j)]
            instances["annotations"].append(
                {
                    "segmentation": [[x1, y1, x2, y1, x2, y2, x1, y2]],
                    "area": float(s.scene.objects[j].pixels),
                    "iscrowd": 0,
                    "image_id": image_ids[s.index],
                    "bbox": [x1, y1, round(x2 - x1, 2), round(y2 - y1, 2)],
                    "category_id": cats[(s.index, j)],
                    "id": ann_ids[(s.index, j)],
                }
            )
    inst_bytes = _json(instances)

    rows: list[dict[str, Any]] = []
    refcoco_val: list[tuple[_Ref, _Shot]] = []
    styles = (("refcoco", ("unc", "google")), ("refcoco+", ("unc",)), ("refcocog", ("umd", "google")))
    for d, (name, split_bys) in enumerate(styles):
        primary = split_bys[0]
        alt_key = None if len(split_bys) == 1 else ("google" if name == "refcoco" else "g_google")
        erng = rng_for(seed, CODES["refer"], 2_000_000 + d)
        refs: list[_Ref] = []
        sent_id = 0
        for s in shots:
            split = splits[primary][s.index]
            objs = [s.scene.objects[j] for j in s.annotated]
            for t, j in enumerate(s.annotated):
                o = s.scene.objects[j]
                person = COCO_OF_KIND[o.kind] == 1
                if (split == "testA" and not person) or (split == "testB" and person):
                    continue
                if o.size < 0.004 or o.occlusion > 0.7:
                    continue
                k = int(erng.integers(1, 4)) if name != "refcocog" else int(erng.integers(1, 3))
                exprs = describe(erng, objs, t, w, h, style=name, k=k)
                if not exprs:
                    continue
                sents = []
                for e in exprs:
                    sents.append((sent_id, e))
                    sent_id += 1
                refs.append(_Ref(len(refs), s.index, j, ann_ids[(s.index, j)], cats[(s.index, j)], sents))
        # a few typed non-ASCII sentences (the refer data has them): first ref of each split kind
        n_accent = 2 if name == "refcoco" else 1
        seen_splits: list[str] = []
        for r in refs:
            sp = splits[primary][r.image_index]
            if sp not in seen_splits and len(seen_splits) < n_accent:
                seen_splits.append(sp)
                r.sents[0] = (r.sents[0][0], accent(r.sents[0][1]))
        folder = out / "refer" / name
        _write(folder / "instances.json", inst_bytes)
        for sb in split_bys:
            key = sb if not (name == "refcocog" and sb == "google") else "g_google"
            _write(
                folder / f"refs({sb}).p",
                _pickle([_ref_record(r, shots, image_ids, key, splits) for r in refs]),
            )
        by_obj = {(r.image_index, r.obj): r for r in refs}
        for s in shots:
            for j in s.annotated:
                key = (s.index, j)
                r = by_obj.get(key)
                rows.append(
                    _row(
                        name,
                        splits[primary][s.index] or "",
                        f"coco/train2014/{s.file_name}",
                        s.file_name,
                        s.scene,
                        s.scene.objects[j],
                        str(ann_ids[key]),
                        cat_name[cats[key]],
                        _from_xywh(instances_box(boxes[key])),
                        orig_category=cat_name[COCO_OF_KIND[s.scene.objects[j].kind]],
                        noise=noise_of.get(key),
                        split_alt=splits[alt_key][s.index] if alt_key else None,
                        ref_id=r.ref_id if r else None,
                        exprs=[(sid, e.sent, e.complexity) for sid, e in r.sents] if r else (),
                    )
                )
        if name == "refcoco":
            refcoco_val = [(r, shots[r.image_index]) for r in refs if splits["unc"][r.image_index] == "val"]
    rows += _write_exchange(out, refcoco_val, boxes, cats, cat_name)
    return rows


def instances_box(b: Box) -> list[float]:
    """The xywh written to instances.json for an xyxy box (width/height rounded as written)."""
    return [b[0], b[1], round(b[2] - b[0], 2), round(b[3] - b[1], 2)]


def _from_xywh(b: Sequence[float]) -> list[float]:
    # what a reader computes: x + w, y + h
    return [b[0], b[1], b[0] + b[2], b[1] + b[3]]


def _ref_record(r: _Ref, shots, image_ids, key: str, splits) -> dict[str, Any]:
    s = shots[r.image_index]
    return {
        "ref_id": r.ref_id,
        "ann_id": r.ann_id,
        "image_id": image_ids[r.image_index],
        "category_id": r.category_id,
        "split": splits[key][r.image_index],
        "sent_ids": [sid for sid, _ in r.sents],
        "file_name": f"{s.file_name[:-4]}_{r.ann_id}.jpg",  # not a real file: resolve via image_id
        "sentences": [
            {"raw": e.raw, "sent": e.sent, "tokens": list(e.tokens), "sent_id": sid} for sid, e in r.sents
        ],
    }


def _write_exchange(out: Path, val: list[tuple[_Ref, _Shot]], boxes, cats, cat_name) -> list[dict[str, Any]]:
    """VLM-R1 REC JSONL (one line per sentence) and an lmms-lab parquet (one row per ref)."""
    rows: list[dict[str, Any]] = []
    lines = []
    table: dict[str, list] = {
        k: []
        for k in (
            "question_id",
            "image",
            "question",
            "answer",
            "segmentation",
            "bbox",
            "iscrowd",
            "file_name",
        )
    }
    for r, s in val:
        key = (r.image_index, r.obj)
        x1, y1, x2, y2 = boxes[key]
        o = s.scene.objects[r.obj]
        ib = [math.floor(v + 0.5) for v in (x1, y1, x2, y2)]
        for sid, e in r.sents:
            lines.append(
                _json(
                    {
                        "id": sid,
                        "image": s.file_name,
                        "conversations": [
                            {"from": "human", "value": REC_PROMPT.format(e.sent)},
                            {"from": "gpt", "value": f"[{ib[0]}, {ib[1]}, {ib[2]}, {ib[3]}]"},
                        ],
                    }
                )
            )
            rows.append(
                _row(
                    "vlmr1-jsonl",
                    "val",
                    f"coco/train2014/{s.file_name}",
                    s.file_name,
                    s.scene,
                    o,
                    str(sid),
                    cat_name[cats[key]],
                    [float(v) for v in ib],
                    exprs=[(sid, e.sent, e.complexity)],
                    ref_id=r.ref_id,
                )
            )
        xywh = instances_box(boxes[key])
        qid = f"refcoco_val_{r.ref_id}"
        table["question_id"].append(qid)
        table["image"].append({"bytes": _bytes_jpeg(s.scene.image), "path": s.file_name})
        table["question"].append(LMMS_QUESTION)
        table["answer"].append([e.sent for _, e in r.sents])
        table["segmentation"].append([x1, y1, x2, y1, x2, y2, x1, y2])
        table["bbox"].append([float(v) for v in xywh])
        table["iscrowd"].append(0)
        table["file_name"].append(s.file_name)
        rows.append(
            _row(
                "lmms-parquet",
                "val",
                f"coco/train2014/{s.file_name}",
                s.file_name,
                s.scene,
                o,
                qid,
                cat_name[cats[key]],
                _from_xywh(xywh),
                ref_id=r.ref_id,
                exprs=[(sid, e.sent, e.complexity) for sid, e in r.sents],
            )
        )
    _write(out / "vlmr1" / "rec_val.jsonl", b"".join(line + b"\n" for line in lines))
    schema = pa.schema(
        [
            ("question_id", pa.string()),
            ("image", pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
            ("question", pa.string()),
            ("answer", pa.list_(pa.string())),
            ("segmentation", pa.list_(pa.float64())),
            ("bbox", pa.list_(pa.float64())),
            ("iscrowd", pa.int8()),
            ("file_name", pa.string()),
        ]
    )
    path = out / "lmms" / "val-00000-of-00001.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(table, schema=schema), path, compression="none")  # bytes independent of codecs
    return rows


# ----------------------------------------------------------------------------------------------
# CODA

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

    scenes = _render(seed, code, n_images, make)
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
        _write(root / "images" / fn, _bytes_jpeg(sc.image))
        c = sc.conditions
        weather = "rainy" if c.rain else ("cloudy" if c.fog > 0 else "sunny")
        images.append(
            {
                "id": i + 1,
                "file_name": fn,
                "width": sc.width,
                "height": sc.height,
                "period": "night" if c.night else "day",
                "weather": weather,
            }
        )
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
                _row(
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
    _write(root / "annotations.json", _json(coco))
    return rows


# ----------------------------------------------------------------------------------------------
# BDD100K: 2018 labels (val) and det_20 Scalabel (train)

BDD_MIX = {
    "car": 5.0,
    "pedestrian": 2.0,
    "truck": 1.0,
    "bus": 0.6,
    "cyclist": 0.6,
    "bicycle": 0.4,
    "motorcycle": 0.4,
    "traffic_light": 1.2,
    "sign_mandatory": 0.4,
    "sign_prohibitory": 0.4,
    "sign_warning": 0.4,
}
BDD_2018 = {"pedestrian": "person", "cyclist": "rider", "bicycle": "bike", "motorcycle": "motor"}
BDD_2020 = {"pedestrian": "pedestrian", "cyclist": "rider", "bicycle": "bicycle", "motorcycle": "motorcycle"}
BDD_VOCAB_2020 = (
    "pedestrian",
    "rider",
    "car",
    "truck",
    "bus",
    "motorcycle",
    "bicycle",
    "traffic light",
    "traffic sign",
)
BDD_SCENES = ("city street", "city street", "highway", "residential", "parking lot", "gas stations", "tunnel")
BDD_CLEAR = ("clear", "clear", "overcast", "partly cloudy")
LIGHT_2020 = {"red": "R", "yellow": "Y", "green": "G"}


def _bdd_category(kind: str, legacy: bool) -> str:
    if kind.startswith("sign_"):
        return "traffic sign"
    if kind == "traffic_light":
        return "traffic light"
    return (BDD_2018 if legacy else BDD_2020).get(kind, kind)


def _bdd_attrs(rng: np.random.Generator, c: Conditions, i: int) -> dict[str, str]:
    weather = "rainy" if c.rain else ("foggy" if c.fog > 0 else BDD_CLEAR[int(rng.integers(len(BDD_CLEAR)))])
    tod = {"day": "daytime", "dusk": "dawn/dusk", "night": "night"}[c.timeofday]
    sc = BDD_SCENES[int(rng.integers(len(BDD_SCENES)))]
    if i == 7:  # the value sets include "undefined"
        weather = weather if c.rain or c.fog > 0 else "undefined"
        sc = "undefined"
    return {"weather": weather, "scene": sc, "timeofday": tod}


def _bdd_names(rng: np.random.Generator, n: int) -> list[str]:
    names: list[str] = []
    while len(names) < n:
        a, b = (int(v) for v in rng.integers(0, 2**32, size=2, dtype=np.uint64))
        nm = f"{a:08x}-{b:08x}.jpg"
        if nm not in names:
            names.append(nm)
    return names


def build_bdd(
    out: Path, seed: int, n_train: int, n_val: int, noise: float, n_test: int = 0
) -> list[dict[str, Any]]:
    """det_20 train (with ``noise``), 2018-format val and, for the reproduction benchmark, a
    det_20 ``test`` file (``det_test.json``: the public test set has no labels; ours does)."""
    rows: list[dict[str, Any]] = []
    splits = [("train", n_train, CODES["bdd_train"]), ("val", n_val, CODES["bdd_val"])]
    if n_test:
        splits.append(("test", n_test, BENCH_CODES["bdd_test"]))
    for split, n, code in splits:
        legacy = split == "val"

        def make(rng, i, legacy=legacy):
            if not legacy and i == 4:  # an empty frame: no objects, and (det_20) no "labels" key
                return scene(rng, mix=BDD_MIX, n_objects=(0, 0), conditions=Conditions())
            return scene(rng, mix=BDD_MIX, n_objects=(3, 10))

        scenes = _render(seed, code, n, make)
        names = _bdd_names(rng_for(seed, code, 1_000_000), n)
        arng = rng_for(seed, code, 1_000_001)
        brng = rng_for(seed, code, 1_000_002)
        keys = [(i, j) for i, sc in enumerate(scenes) for j in range(len(sc.objects))]
        # traps on det_20 (train): other vehicle (ignored), capitalised "Occluded", zero-width box
        traps: dict[tuple[int, int], str] = {}
        if not legacy:
            cars = [k for k in keys if scenes[k[0]].objects[k[1]].kind == "car"]
            signs = [k for k in keys if scenes[k[0]].objects[k[1]].kind.startswith("sign_")]
            if cars:
                traps[cars[0]] = "other_vehicle"
            if len(cars) > 1:
                traps[cars[1]] = "capitalised_key"
            if signs:
                traps[signs[0]] = "zero_width"
        plain = [k for k in keys if k not in traps]
        noisy = (
            {plain[q] for q in pick_noisy(rng_for(seed, code, 1_000_003), len(plain), noise)}
            if split == "train"
            else set()
        )
        nrng = rng_for(seed, code, 1_000_004)
        frames = []
        label_id = 0
        for i, sc in enumerate(scenes):
            img_dir = out / "bdd100k" / "images" / "100k" / split
            _write(img_dir / names[i], _bytes_jpeg(sc.image))
            frame: dict[str, Any] = {
                "name": names[i],
                "attributes": _bdd_attrs(arng, sc.conditions, i),
                "timestamp": 10000,
            }
            labels = []
            for j, o in enumerate(sc.objects):
                key = (i, j)
                cat = _bdd_category(o.kind, legacy)
                orig_cat = cat
                box = _jitter_box(brng, o.bbox, sc.width, sc.height, 0.3, 3)
                kind = None
                if key in noisy:
                    box, cat, kind = corrupt(nrng, box, cat, BDD_VOCAB_2020, sc.width, sc.height)
                    box = tuple(round(v, 3) for v in box)  # type: ignore[assignment]
                trap = traps.get(key)
                if trap == "other_vehicle":
                    cat = orig_cat = "other vehicle"
                if trap == "zero_width":
                    box = (box[0], box[1], box[0], box[3])
                occ, trunc = o.occlusion >= 0.2, o.truncated
                if legacy:
                    light = o.light or "none"
                    attrs: dict[str, Any] = {"occluded": occ, "truncated": trunc, "trafficLightColor": light}
                    lid: Any = label_id
                else:
                    attrs = {
                        "occluded": occ,
                        "truncated": trunc,
                        "trafficLightColor": LIGHT_2020.get(o.light or "", "NA"),
                    }
                    if trap == "capitalised_key":
                        attrs = {
                            "Occluded": occ,
                            "truncated": trunc,
                            "trafficLightColor": attrs["trafficLightColor"],
                        }
                    lid = str(label_id)
                label_id += 1
                labels.append(
                    {
                        "id": lid,
                        "category": cat,
                        "attributes": attrs,
                        "manualShape": True,
                        "manualAttributes": True,
                        "box2d": {"x1": box[0], "y1": box[1], "x2": box[2], "y2": box[3]},
                    }
                )
                rows.append(
                    _row(
                        "bdd100k",
                        split,
                        f"bdd100k/images/100k/{split}/{names[i]}",
                        names[i],
                        sc,
                        o,
                        str(lid),
                        cat,
                        box,
                        orig_category=orig_cat,
                        noise=kind,
                        trap=trap,
                    )
                )
            if legacy:  # lanes: poly2d labels without box2d (skipped by a box reader)
                for (x0, y0), (x1, y1) in sc.lanes:
                    labels.append(
                        {
                            "id": label_id,
                            "category": "lane",
                            "attributes": {
                                "laneDirection": "parallel",
                                "laneStyle": "dashed",
                                "laneType": "road curb",
                            },
                            "manualShape": True,
                            "manualAttributes": True,
                            "poly2d": [
                                {
                                    "vertices": [[round(x0, 3), round(y0, 3)], [round(x1, 3), round(y1, 3)]],
                                    "types": "LL",
                                    "closed": False,
                                }
                            ],
                        }
                    )
                    label_id += 1
            if labels or legacy:
                frame["labels"] = labels
            frames.append(frame)
        if legacy:
            path = out / "bdd100k" / "labels" / "bdd100k_labels_images_val.json"
        else:
            path = out / "bdd100k" / "labels" / "det_20" / f"det_{split}.json"
        _write(path, _json(frames, indent=None))
    return rows


# ----------------------------------------------------------------------------------------------
# CCTSDB 2021 (VOC XML + PNG)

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
    scenes = _render(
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
        _write(root / "images" / f"{stem}.png", _bytes_png(sc.image))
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
                _row(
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
        _write(root / "XML" / f"{stem}.xml", _voc(f"{stem}.png", sc.width, sc.height, objs))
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


def write_latent(path: Path, rows: list[dict[str, Any]]) -> None:
    # uncompressed, like the lmms file: a codec's bytes may vary by build, the encodings do not
    pq.write_table(pa.Table.from_pylist(rows, schema=LATENT), path, compression="none")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


__all__ = [
    "KINDS",
    "LATENT",
    "build_bdd",
    "build_cctsdb",
    "build_coda",
    "build_refer",
    "corrupt",
    "pick_noisy",
    "rng_for",
    "sample_conditions",
    "write_latent",
]
