"""lmms-lab RefCOCO parquet (``lmms-parquet``): expressions, xywh boxes and embedded image bytes."""

from __future__ import annotations

import functools
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from curate.convert.coco import as_bool, as_id, xywh_to_xyxy
from curate.convert.core import Collector, ConvertError, stable_id
from curate.convert.exchange import Targets, files_with_splits, record_json

_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]")
LMMS_COLUMNS = ("question_id", "image", "answer", "bbox", "iscrowd", "file_name")
LMMS_REQUIRED = ("image", "answer", "bbox")


def safe_image_name(name: str) -> str:
    """A plain file name for ``name`` that cannot leave its folder; names that had to change get a
    hash of the original so two different sources never share a file."""
    base = re.split(r"[\\/]", name)[-1]
    clean = _UNSAFE_CHARS.sub("_", base).lstrip(".")[:150]
    if clean != name or not clean:
        stem, ext = os.path.splitext(clean)
        clean = f"{stem or 'image'}-{stable_id(name)[:10]}{ext if len(ext) <= 8 else ''}"
    return clean


def write_atomic(folder: Path, name: str, data: bytes) -> None:
    """Write ``folder/name`` via a temp file + rename; an identical file already there is kept."""
    dest = folder / name
    try:
        if dest.is_file() and not dest.is_symlink() and dest.stat().st_size == len(data):
            if dest.read_bytes() == data:
                return
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, dest)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as e:
        raise ConvertError(f"{dest}: cannot write extracted image: {e.strerror or e}") from None


def _parquet_files(root: Path | None, ann: Path | None) -> list[Path]:
    if ann is not None:
        if ann.is_dir():
            raise ConvertError(f"{ann}: is a directory, expected a parquet file (or pass it as --root)")
        if not ann.is_file():
            raise ConvertError(f"{ann}: file not found")
        return [ann]
    assert root is not None
    files = sorted(p for p in root.rglob("*.parquet") if p.is_file())
    if not files:
        raise ConvertError(f"{root}: no *.parquet files under the folder")
    return files


def _image_folder(images: Path | None, extra: dict[str, Any]) -> Path:
    folder = extra.get("workspace_images") or images
    if folder is None:
        raise ConvertError(
            "lmms-parquet: the images are embedded in the parquet; give --images DIR to extract them into"
        )
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConvertError(f"{folder}: cannot create the image folder: {e.strerror or e}") from None
    return folder


def _iter_rows(path: Path, batch_size: int = 64):
    try:
        pf = pq.ParquetFile(path)
        names = pf.schema_arrow.names
        missing = [c for c in LMMS_REQUIRED if c not in names]
        if missing:
            raise ConvertError(f"{path}: not an lmms-lab REC parquet: no column(s) {', '.join(missing)}")
        cols = [c for c in LMMS_COLUMNS if c in names]
        for batch in pf.iter_batches(batch_size=batch_size, columns=cols):
            yield from batch.to_pylist()
    except (pa.ArrowException, OSError) as e:
        raise ConvertError(f"{path}: not a readable parquet file: {str(e).splitlines()[0]}") from None


def _reject_row(col: Collector, source: str, key: str, row: dict, split: str, reason: str, why: str) -> None:
    col.reject("expression", source, key, reason, f"{why}: {record_json(_row_detail(row))}", split)


def _row_detail(row: dict) -> dict:
    """The row minus its image bytes (a reject keeps the record, not a megabyte of JPEG)."""
    img = row.get("image")
    shown = {k: v for k, v in row.items() if k != "image"}
    if isinstance(img, dict):
        b = img.get("bytes")
        shown["image"] = {"path": img.get("path"), "bytes": None if b is None else f"<{len(b)} bytes>"}
    return shown


def read_lmms(
    root: Path | None,
    images: Path | None,
    split: str | None,
    ann: Path | None = None,
    **extra: Any,
) -> Collector:
    files = files_with_splits(_parquet_files(root, ann), split, root if ann is None else None)
    folder = _image_folder(images, extra)
    col = Collector("lmms-parquet", folder)
    targets = Targets(col)
    image_source: dict[str, str] = {}
    written: dict[str, str] = {}  # safe file name -> image key it holds (collision guard)
    for path, fsplit in files:
        source = path.name
        for i, row in enumerate(_iter_rows(path)):
            qid = as_id(row.get("question_id"))
            key = qid or f"row {i}"

            reject = functools.partial(_reject_row, col, source, key, row, fsplit)
            img = row.get("image")
            data = img.get("bytes") if isinstance(img, dict) else img
            if not isinstance(data, bytes) or not data:
                reject("missing_image_bytes", "the row embeds no image bytes")
                continue
            name = next(
                (
                    v.strip()
                    for v in (row.get("file_name"), img.get("path") if isinstance(img, dict) else None)
                    if isinstance(v, str) and v.strip()
                ),
                None,
            )
            image = name or f"sha1-{stable_id(data)}"
            box = xywh_to_xyxy(row.get("bbox"))
            if box is None:
                reject("unparseable_box", "bbox is not 4 numbers (x, y, w, h)")
                continue
            answers = row.get("answer")
            if isinstance(answers, str):
                answers = [answers]
            if not isinstance(answers, list):
                reject("malformed_record", "answer is not a list of expressions")
                continue
            if not answers:
                reject("no_expression", "answer holds no expression")
                continue
            if image not in image_source:
                fname = safe_image_name(image)
                if written.get(fname, image) != image:  # two sources, one sanitised name
                    fname = safe_image_name(f"{image}\x00{len(written)}")
                write_atomic(folder, fname, data)
                written[fname] = image
                targets.image_files[image] = fname
                image_source[image] = source
            obj = targets.object_for(image, box, fsplit, source, iscrowd=bool(as_bool(row.get("iscrowd"))))
            for k, text in enumerate(answers):
                sid = f"{key}#{k}" if qid else f"{source}:{key}#{k}"
                if not isinstance(text, str):
                    col.reject("expression", source, sid, "malformed_expression", record_json(text), fsplit)
                    continue
                col.add_expr(
                    source=source,
                    source_id=sid,
                    image_source_id=image,
                    object_source_id=obj,
                    text=text,
                    split=fsplit,
                )
    targets.emit_images(image_source)
    return col
