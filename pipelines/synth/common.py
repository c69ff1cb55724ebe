"""What every publisher's writer shares: image codes and generators, label noise, latent rows, bytes.

One writer per publisher, mirroring ``curate/convert/``: ``refer`` (RefCOCO family), ``exchange``
(VLM-R1 JSONL, lmms parquet, from RefCOCO val), ``coda``, ``bdd``, ``cctsdb``.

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

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from pipelines.synth.scene import Scene, SceneObject

Box = tuple[float, float, float, float]

CODES = {"refer": 1, "coda": 2, "bdd_train": 3, "bdd_val": 4, "cctsdb": 5}
# the reproduction benchmark's extra splits (pipelines/reproduce/data.py): their own image generators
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


def jpeg_bytes(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=88, subsampling=2, optimize=False, progressive=False)
    return buf.getvalue()


def png_bytes(img: Image.Image) -> bytes:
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


def write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def json_bytes(obj: Any, indent: int | None = None) -> bytes:
    # fixed key order comes from construction; ensure_ascii=False keeps the non-ASCII sentences UTF-8
    return json.dumps(
        obj, ensure_ascii=False, indent=indent, separators=(",", ":") if indent is None else None
    ).encode()


def pickle_bytes(obj: Any) -> bytes:
    """Protocol 2 (what the refer toolkit's files use) with no memo, so bytes depend only on values."""
    buf = io.BytesIO()
    p = pickle.Pickler(buf, protocol=2)
    p.fast = True  # no memo: equal strings are written out each time, whatever object identity says
    p.dump(obj)
    return buf.getvalue()


def xyxy(b: Sequence[float]) -> list[float]:
    return [float(v) for v in b]


def jitter_box(rng: np.random.Generator, b: Box, w: int, h: int, amount: float, ndigits: int) -> Box:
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


def latent_row(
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
        "bbox": xyxy(bbox),
        "orig_bbox": xyxy(o.bbox),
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
class Shot:
    """One rendered image and the objects the format annotates (index into scene.objects)."""

    index: int
    scene: Scene
    file_name: str
    annotated: list[int]


def render(seed: int, code: int, n: int, make) -> list[Scene]:
    return [make(rng_for(seed, code, i), i) for i in range(n)]


def write_latent(path: Path, rows: list[dict[str, Any]]) -> None:
    # uncompressed, like the lmms file: a codec's bytes may vary by build, the encodings do not
    pq.write_table(pa.Table.from_pylist(rows, schema=LATENT), path, compression="none")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def instances_box(b: Box) -> list[float]:
    """The xywh written to instances.json for an xyxy box (width/height rounded as written)."""
    return [b[0], b[1], round(b[2] - b[0], 2), round(b[3] - b[1], 2)]


def from_xywh(b: Sequence[float]) -> list[float]:
    # what a reader computes: x + w, y + h
    return [b[0], b[1], b[0] + b[2], b[1] + b[3]]
