"""The embedded sample data: small synthetic driving scenes, written in every real source format.

``write_all(out)`` renders a few hundred 320x180 driving frames (256x192 "COCO" frames for the
refer family), each object drawn with its own learnable shape and colour, and writes them in the
publishers' layouts (shared docs/formats.md), traps included: CODA boxes past the image, a tiny
box, ``iscrowd: false`` and ``suitcace``; BDD100K legacy names, a lane label with no ``box2d``, an
``other vehicle``, a capitalised ``Occluded``, a frame with no ``labels`` and a zero-width box;
CCTSDB 1-based VOC with a ``mandatoty`` and a ``Warning `` name; refer pickles whose
``file_name`` is not a real file, and non-ASCII sentences. ``<out>/latent.parquet`` holds the
truth for every written object (true box, occlusion, truncation, size, conditions, expression
complexity, injected label noise, which trap it carries): see ``common.LATENT``.

Label noise: ``noise`` (default 0.05) of the boxes in *train* splits (refer train images, BDD100K
det_20 train, CCTSDB) are shifted, rescaled or given another category; recorded per object.

The same seed gives the same bytes on every machine (``pipelines/synth_hashes.json`` records them
for seed 0 and the tests regenerate and compare). Output is written to a temporary sibling folder and
renamed into place with a completion marker; a rerun with the same parameters does nothing.

Run it: ``python -m pipelines.synth OUT`` (or ``curate sample --out OUT``). Then convert each with:

    curate convert refcoco  --root OUT/refer/refcoco  --images OUT/coco/train2014 --split-by unc
    curate convert refcoco+ --root OUT/refer/refcoco+ --images OUT/coco/train2014 --split-by unc
    curate convert refcocog --root OUT/refer/refcocog --images OUT/coco/train2014 --split-by umd
    curate convert coda     --root OUT/coda/val
    curate convert bdd100k  --ann OUT/bdd100k/labels/det_20/det_train.json --images OUT/bdd100k/images/100k/train --split train
    curate convert bdd100k  --ann OUT/bdd100k/labels/bdd100k_labels_images_val.json --images OUT/bdd100k/images/100k/val --split val
    curate convert cctsdb   --root OUT/cctsdb --split train
    curate convert vlmr1-jsonl  --ann OUT/vlmr1/rec_val.jsonl --images OUT/coco/train2014 --split val
    curate convert lmms-parquet --ann OUT/lmms/val-00000-of-00001.parquet --split val

(``refs(google).p`` also exists for refcoco and refcocog: ``--split-by google``.) The VLM-R1 image
paths are relative to ``OUT/coco/train2014``, hence its ``--images``; the lmms parquet embeds its
images. BDD100K labels carry no image size: the converter reads it from the JPEGs (320x180, or
pass ``--image-size 320x180``). ``command(entry)`` renders these lines from ``write_all``'s result.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from core.errors import CurateError
from pipelines.synth import bdd, cctsdb, coda, common, refer
from pipelines.synth.common import LATENT, corrupt, pick_noisy, rng_for
from pipelines.synth.refexp import Expression, describe
from pipelines.synth.scene import KINDS, SPECS, Conditions, Scene, SceneObject, sample_conditions, scene

GENERATOR_VERSION = 1  # bump when the output changes on purpose (and re-record the hashes)
DEFAULT_SIZES: dict[str, int] = {"refer": 60, "coda": 40, "bdd_train": 60, "bdd_val": 30, "cctsdb": 30}
MARKER = ".synth-complete.json"
HASHES = Path(__file__).resolve().parent.parent / "synth_hashes.json"


class SynthError(CurateError):
    """The output folder cannot be used (one line)."""


def params(seed: int = 0, noise: float = 0.05, **sizes: int) -> dict[str, Any]:
    unknown = sorted(set(sizes) - set(DEFAULT_SIZES))
    if unknown:
        raise SynthError(f"unknown size(s) {', '.join(unknown)} (known: {', '.join(DEFAULT_SIZES)})")
    if not isinstance(seed, int) or seed < 0:
        raise SynthError(f"seed must be a non-negative integer, got {seed!r}")
    if not 0.0 <= noise <= 1.0:
        raise SynthError(f"noise must lie in [0, 1], got {noise!r}")
    full = {k: int(sizes.get(k, v)) for k, v in DEFAULT_SIZES.items()}
    if any(v < 0 for v in full.values()) or full["bdd_train"] and full["bdd_train"] < 5:
        raise SynthError("sizes must be >= 0 (bdd_train 0 or >= 5: its traps need a few frames)")
    return {"generator": GENERATOR_VERSION, "seed": seed, "noise": float(noise), "sizes": full}


def entries(out: Path) -> dict[str, dict[str, Any]]:
    """{name: keyword arguments of ``curate.convert.convert`` (``convert(**entry)``)} for ``out``."""
    out = Path(out)
    coco = out / "coco" / "train2014"
    bdd = out / "bdd100k"
    return {
        "refcoco": {
            "dataset": "refcoco",
            "root": out / "refer" / "refcoco",
            "images": coco,
            "split_by": "unc",
        },
        "refcoco+": {
            "dataset": "refcoco+",
            "root": out / "refer" / "refcoco+",
            "images": coco,
            "split_by": "unc",
        },
        "refcocog": {
            "dataset": "refcocog",
            "root": out / "refer" / "refcocog",
            "images": coco,
            "split_by": "umd",
        },
        "coda": {"dataset": "coda", "root": out / "coda" / "val"},
        "bdd100k-train": {
            "dataset": "bdd100k",
            "ann": bdd / "labels" / "det_20" / "det_train.json",
            "images": bdd / "images" / "100k" / "train",
            "split": "train",
        },
        "bdd100k-val": {
            "dataset": "bdd100k",
            "ann": bdd / "labels" / "bdd100k_labels_images_val.json",
            "images": bdd / "images" / "100k" / "val",
            "split": "val",
        },
        "cctsdb": {"dataset": "cctsdb", "root": out / "cctsdb", "split": "train"},
        "vlmr1-jsonl": {
            "dataset": "vlmr1-jsonl",
            "ann": out / "vlmr1" / "rec_val.jsonl",
            "images": coco,
            "split": "val",
        },
        "lmms-parquet": {
            "dataset": "lmms-parquet",
            "ann": out / "lmms" / "val-00000-of-00001.parquet",
            "split": "val",
        },
    }


def command(entry: dict[str, Any]) -> str:
    """The ``curate convert`` line for one ``entries`` value."""
    parts = ["curate", "convert", entry["dataset"]]
    for key, flag in (
        ("root", "--root"),
        ("ann", "--ann"),
        ("images", "--images"),
        ("split_by", "--split-by"),
        ("split", "--split"),
    ):
        if entry.get(key) is not None:
            parts += [flag, str(entry[key])]
    return " ".join(parts)


def _read_marker(out: Path) -> dict[str, Any] | None:
    try:
        return json.loads((out / MARKER).read_text())
    except (OSError, ValueError):
        return None


def _generate(root: Path, p: dict[str, Any]) -> None:
    seed, noise, sz = p["seed"], p["noise"], p["sizes"]
    rows = refer.build_refer(root, seed, sz["refer"], noise) if sz["refer"] else []
    rows += coda.build_coda(root, seed, sz["coda"]) if sz["coda"] else []
    rows += bdd.build_bdd(root, seed, sz["bdd_train"], sz["bdd_val"], noise)
    rows += cctsdb.build_cctsdb(root, seed, sz["cctsdb"], noise) if sz["cctsdb"] else []
    common.write_latent(root / "latent.parquet", rows)


def file_hashes(root: Path) -> dict[str, str]:
    """sha256 of every file under root (the marker excepted), by POSIX relative path."""
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != MARKER)
    return {p.relative_to(root).as_posix(): common.sha256(p) for p in files}


def write_all(out: Path, seed: int = 0, *, noise: float = 0.05, **sizes: int) -> dict[str, dict[str, Any]]:
    """Write the sample datasets under ``out`` (idempotent, atomic) and return ``entries(out)``.

    ``sizes``: refer (COCO images shared by refcoco/+/g), coda, bdd_train, bdd_val, cctsdb.
    An existing ``out`` made by another run is replaced; one holding anything else is refused.
    """
    out = Path(out)
    materialise(out, params(seed, noise, **sizes), _generate)
    return entries(out)


def materialise(out: Path, p: dict[str, Any], generate) -> None:
    """Run ``generate(tmp, p)`` into a temporary sibling of ``out`` and rename it into place with a
    marker holding ``p`` and the file hashes; nothing happens when ``out``'s marker already holds
    ``p``. A folder without a marker that is not empty is refused (it is not ours to replace)."""
    have = _read_marker(out)
    if have is not None and {k: have.get(k) for k in p} == p:
        return
    if out.exists() and (not out.is_dir() or (have is None and any(out.iterdir()))):
        raise SynthError(f"{out}: exists and is not a sample-data folder; refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir()
        generate(tmp, p)
        (tmp / MARKER).write_text(
            json.dumps({**p, "files": file_hashes(tmp)}, indent=1, sort_keys=True) + "\n"
        )
        done = _read_marker(out)
        if done is not None and {k: done.get(k) for k in p} == p:
            shutil.rmtree(tmp)  # another process finished the same work first
            return
        old = None
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
        tmp.rename(out)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def recorded_hashes() -> dict[str, Any]:
    return json.loads(HASHES.read_text())


def record_hashes(out: Path) -> Path:
    """Store ``out``'s file hashes (default parameters only) as the reference other machines must match."""
    have = _read_marker(Path(out))
    if have is None or {k: have.get(k) for k in params()} != params():
        raise SynthError(f"{out}: not generated with the default parameters (seed 0); cannot record it")
    HASHES.write_text(json.dumps(have, indent=1, sort_keys=True) + "\n")
    return HASHES


__all__ = [
    "DEFAULT_SIZES",
    "GENERATOR_VERSION",
    "KINDS",
    "LATENT",
    "SPECS",
    "Conditions",
    "Expression",
    "Scene",
    "SceneObject",
    "SynthError",
    "command",
    "corrupt",
    "describe",
    "entries",
    "file_hashes",
    "materialise",
    "params",
    "pick_noisy",
    "record_hashes",
    "recorded_hashes",
    "rng_for",
    "sample_conditions",
    "scene",
    "write_all",
]
