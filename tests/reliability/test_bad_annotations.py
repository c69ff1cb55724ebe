"""Bad annotations, every format: each case ends in one line of error or in rejects with a reason.

One table of cases. A case damages a copy of the synthetic sample data (one dataset's files), runs
the real ``curate convert`` and expects either

- ``error``: exit code 1, exactly one line ``error: ...`` naming the file (``names``) and holding the
  reason (``error``), no traceback, nothing written; or
- ``reject``: exit code 0 and a ``rejects`` row of that (kind, reason); for every kind, records in =
  out + rejected, the rejects table holds exactly the rejected rows, and records in equal the
  clean conversion's plus what the case added (``delta``), so no record is lost silently; or
- ``kept``: exit code 0, the odd record converted as it is (same accounting checks).
"""

from __future__ import annotations

import io
import json
import pickle
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curate.safe_pickle import safe_load

from .helpers import assert_one_line_error, convert_counts, curate, db, entries, entry_args

Mutation = Callable[[Path, dict], dict | None]  # (data root, entry) -> {"delta", "args"} or None
GIANT = 200_000  # characters of a gigantic string


@dataclass(frozen=True)
class Case:
    entry: str  # pipelines.synth.entries name
    what: str
    mutate: Mutation
    error: str | None = None  # substring of the one-line error
    names: str | None = None  # file name the error must name
    reject: tuple[str, str] | None = None  # (kind, reason) that must be in rejects
    kept: Callable[[Path], None] | None = None  # checks the converted workspace
    delta: dict[str, int] | None = field(default_factory=dict)  # records added, per kind (None: unchecked)
    base: Mutation | None = None  # turns the sample into this case's clean baseline (CCTSDB TXT)

    @property
    def id(self) -> str:
        return f"{self.entry}: {self.what}"


# ----------------------------------------------------------------------------------------------
# file surgery


def _json_path(e: dict) -> Path:
    if e["dataset"] == "coda":
        return e["root"] / "annotations.json"
    return e["ann"]


def edit_json(path: Path, fn: Callable[[Any], Any]) -> None:
    data = json.loads(path.read_text())
    fn(data)  # edits in place (its return value is ignored)
    path.write_text(json.dumps(data))  # NaN / Infinity as Python's json writes them


def edit_refs(e: dict, fn: Callable[[list], Any]) -> None:
    p = refs_path(e)
    refs = safe_load(p)
    fn(refs)
    p.write_bytes(pickle.dumps(refs, protocol=2))


def refs_path(e: dict) -> Path:
    return e["root"] / f"refs({e['split_by']}).p"


def instances(e: dict) -> Path:
    return e["root"] / "instances.json"


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def empty(path: Path) -> None:
    path.write_bytes(b"")


def make_dir(path: Path) -> None:
    path.unlink()
    path.mkdir()
    (path / "inside.txt").write_text("a folder where a file should be")


def non_utf8(path: Path) -> None:
    data = path.read_bytes()
    i = data.index(b'"', 10) + 1  # inside the first string value
    path.write_bytes(data[:i] + b"\xff\xfe\xc3\x28" + data[i:])


def append_line(path: Path, line: str | bytes) -> None:
    raw = line.encode() if isinstance(line, str) else line
    with path.open("ab") as f:
        f.write(raw + b"\n")


def first_ref(e: dict) -> dict:
    return safe_load(refs_path(e))[0]


def _image_of_ref(e: dict) -> Path:
    ref = first_ref(e)
    data = json.loads(instances(e).read_text())
    im = next(i for i in data["images"] if i["id"] == ref["image_id"])
    return e["images"] / im["file_name"]


def _edit_ann_of_first_ref(e: dict, fn: Callable[[dict], None]) -> None:
    ann_id = first_ref(e)["ann_id"]

    def go(d):
        fn(next(a for a in d["annotations"] if a["id"] == ann_id))

    edit_json(instances(e), go)


def _drop_size_of_first_ref_image(e: dict) -> None:
    image_id = first_ref(e)["image_id"]

    def go(d):
        im = next(i for i in d["images"] if i["id"] == image_id)
        im.pop("width"), im.pop("height")

    edit_json(instances(e), go)


def corrupt_image(path: Path) -> None:
    path.write_bytes(b"\xff\xd8\xff\xe0 this is not a JPEG any more" * 3)


def _ref(ref_id: int, ann_id, image_id, sentences, split="train", **kw) -> dict:
    return dict(ref_id=ref_id, ann_id=ann_id, image_id=image_id, split=split, sentences=sentences, **kw)


def _sent(sent_id, text="the thing on the left") -> dict:
    return {"sent_id": sent_id, "sent": text, "raw": text, "tokens": text.split()}


def add_ref(e: dict, **kw) -> None:
    r0 = first_ref(e)
    ref = _ref(
        kw.pop("ref_id", 90001),
        kw.pop("ann_id", r0["ann_id"]),
        kw.pop("image_id", r0["image_id"]),
        kw.pop("sentences", [_sent(990001)]),
        **kw,
    )
    edit_refs(e, lambda refs: refs.append(ref))


# ---- coda (COCO json)


def coda_json(e: dict) -> Path:
    return e["root"] / "annotations.json"


def coda_add_ann(**kw) -> Mutation:
    def go(root: Path, e: dict):
        def f(d):
            a = {"id": 90001, "image_id": d["images"][0]["id"], "category_id": 3, "bbox": [10, 10, 20, 20]}
            a.update(kw)
            for k in [k for k, v in a.items() if v is _DROP]:
                del a[k]
            d["annotations"].append(a)

        edit_json(coda_json(e), f)

    return go


_DROP = object()


def coda_add_image(record, images: int = 1, objects: int = 0) -> Mutation:
    def go(root: Path, e: dict):
        edit_json(coda_json(e), lambda d: d["images"].append(record(d)))
        return {"delta": {"image": images, "object": objects}}

    return go


def coda_first_image(e: dict) -> Path:
    d = json.loads(coda_json(e).read_text())
    return e["root"] / "images" / d["images"][0]["file_name"]


def coda_objects_of_first_image(e: dict) -> int:
    d = json.loads(coda_json(e).read_text())
    return sum(a["image_id"] == d["images"][0]["id"] for a in d["annotations"])


def coda_drop_first_size(e: dict) -> None:
    def f(d):
        d["images"][0].pop("width"), d["images"][0].pop("height")

    edit_json(coda_json(e), f)


# ---- bdd100k (list of frames)


def bdd_add_label(**box2d_or_fields) -> Mutation:
    def go(root: Path, e: dict):
        lab = {
            "id": "x",
            "category": "car",
            "attributes": {},
            "box2d": {"x1": 10, "y1": 10, "x2": 40, "y2": 30},
        }
        lab.update(box2d_or_fields)
        edit_json(e["ann"], lambda d: d[0].setdefault("labels", []).append(lab))
        return {"delta": {"object": 1}}

    return go


def bdd_first_image(e: dict) -> Path:
    return e["images"] / json.loads(e["ann"].read_text())[0]["name"]


def bdd_n_labels(e: dict, i: int = 0) -> int:
    return len(json.loads(e["ann"].read_text())[i].get("labels") or [])


# ---- cctsdb (VOC XML, TXT)

VOC = """<annotation><filename>{name}</filename><size><width>320</width><height>180</height></size>
<object><name>{cls}</name><difficult>0</difficult><bndbox><xmin>{x1}</xmin><ymin>{y1}</ymin><xmax>{x2}</xmax><ymax>{y2}</ymax></bndbox></object>
</annotation>"""


def cct_add_xml(
    name="zz-extra.png", cls="warning", x1="10", y1="10", x2="40", y2="40", text=None
) -> Mutation:
    def go(root: Path, e: dict):
        if name == "zz-extra.png":
            shutil.copy(sorted((e["root"] / "images").glob("*.png"))[0], e["root"] / "images" / name)
        body = text if text is not None else VOC.format(name=name, cls=cls, x1=x1, y1=y1, x2=x2, y2=y2)
        path = e["root"] / "XML" / "zz-extra.xml"
        path.write_bytes(body if isinstance(body, bytes) else body.encode())
        return {"delta": {"image": 1, "object": 0 if text is not None else 1}}

    return go


def cct_xml(e: dict, n: int = 0) -> Path:
    return sorted((e["root"] / "XML").glob("*.xml"))[n]


def cct_objects(path: Path) -> int:
    return path.read_text().count("<object>")


def txt_entry(e: dict) -> Path:
    """The CCTSDB sample as a TXT label file (``file;x1;y1;x2;y2;class``), replacing XML/."""
    import xml.etree.ElementTree as ET

    lines = []
    for p in sorted((e["root"] / "XML").glob("*.xml")):
        root = ET.parse(p).getroot()
        for obj in root.findall("object"):
            b = obj.find("bndbox")
            coords = [b.find(t).text for t in ("xmin", "ymin", "xmax", "ymax")]
            lines.append(";".join([root.find("filename").text, *coords, obj.find("name").text]))
    shutil.rmtree(e["root"] / "XML")
    path = e["root"] / "labels.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def as_txt(root: Path, e: dict) -> None:
    txt_entry(e)


def cct_txt(line: str | bytes | None = None, images: int = 0, objects: int = 1, then=None) -> Mutation:
    def go(root: Path, e: dict):
        path = e["root"] / "labels.txt"
        if line is not None:
            append_line(path, line)
        if then is not None:
            return then(path, e)
        return {"delta": {"image": images, "object": objects}}

    return go


# ---- vlmr1-jsonl


def vl_line(image="COCO_train2014_000000522594.jpg", answer="[10, 10, 40, 40]", **kw) -> str:
    rec = {
        "id": 9001,
        "image": image,
        "conversations": [
            {"from": "human", "value": "<image>Please provide the bounding box of the region: the red car."},
            {"from": "gpt", "value": answer},
        ],
    }
    rec.update(kw)
    return json.dumps(rec)


def vl_add(line: str | bytes, expressions=1, images=0, objects=0) -> Mutation:
    def go(root: Path, e: dict):
        append_line(e["ann"], line)
        return {"delta": {"expression": expressions, "image": images, "object": objects}}

    return go


# ---- lmms-parquet


def lmms_edit(fn: Callable[[list[dict]], Any], schema_fn=None) -> Mutation:
    def go(root: Path, e: dict):
        t = pq.read_table(e["ann"])
        rows = t.to_pylist()
        delta = fn(rows)
        schema = schema_fn(t.schema) if schema_fn else t.schema
        pq.write_table(pa.Table.from_pylist(rows, schema=schema), e["ann"])
        return {"delta": delta or {}}

    return go


def lmms_add(row_rejected: bool = True, **changes) -> Callable[[list[dict]], dict]:
    """Append a copy of the first row with ``changes``: one expression reject if the row is
    rejected as a whole, else one expression per answer plus a new image and object."""

    def fn(rows):
        r = dict(rows[0], question_id="extra-1", **changes)
        rows.append(r)
        if row_rejected:
            return {"expression": 1}
        return {"expression": len(r["answer"]), "image": 1, "object": 1}

    return fn


def _png_bytes() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (64, 48), (10, 20, 30)).save(buf, format="PNG")
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# the corpus


def _then(*fns):
    def go(root: Path, e: dict):
        out = None
        for f in fns:
            out = f(root, e) or out
        return out

    return go


def on(path_fn: Callable[[dict], Path], op: Callable[[Path], None], delta=None) -> Mutation:
    def go(root: Path, e: dict):
        d = delta(e) if callable(delta) else (delta or {})
        op(path_fn(e))
        return {"delta": d}

    return go


def prep(fn: Callable[[dict], Any], delta=None) -> Mutation:
    def go(root: Path, e: dict):
        before = delta(e) if callable(delta) else delta
        fn(e)
        return {"delta": before or {}}

    return go


def _n_sent(e):
    return {"expression": 1}


CASES: list[Case] = [
    # ---- refcoco / refcoco+ / refcocog: refs pickle + instances.json
    Case(
        "refcoco",
        "refs pickle truncated",
        on(refs_path, truncate),
        error="not a valid pickle",
        names="refs(unc).p",
    ),
    Case("refcoco+", "refs pickle empty", on(refs_path, empty), error="empty file", names="refs(unc).p"),
    Case(
        "refcocog",
        "refs pickle is a directory",
        on(refs_path, make_dir),
        error="is a directory",
        names="refs(umd).p",
    ),
    Case(
        "refcoco",
        "refs pickle holds a dict, not a list",
        prep(lambda e: refs_path(e).write_bytes(pickle.dumps({"refs": []}, protocol=2))),
        error="expected a list of refs",
        names="refs(unc).p",
    ),
    Case(
        "refcoco",
        "refs pickle missing for --split-by",
        on(refs_path, Path.unlink),
        error="no such refs pickle",
        names="refs(unc).p",
    ),
    Case(
        "refcoco",
        "ref without ann_id",
        prep(lambda e: add_ref(e, ann_id=None)),
        reject=("expression", "malformed_ref"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco+",
        "ref whose sentences is a string",
        prep(lambda e: add_ref(e, sentences="the car")),
        reject=("expression", "malformed_ref"),
        delta={"expression": 1},
    ),
    Case(
        "refcocog",
        "ref that is not a dict",
        prep(lambda e: edit_refs(e, lambda r: r.append(["not", "a", "ref"]))),
        reject=("expression", "malformed_ref"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco",
        "sentence with no sent_id",
        prep(lambda e: add_ref(e, sentences=[{"sent": "the car"}])),
        reject=("expression", "malformed_sentence"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco",
        "dangling ann_id",
        prep(lambda e: add_ref(e, ann_id=123456789)),
        reject=("expression", "dangling_object"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco",
        "duplicate sent_id",
        prep(lambda e: add_ref(e, sentences=[_sent(first_ref(e)["sentences"][0]["sent_id"])])),
        reject=("expression", "duplicate_id"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco+",
        "blank sentence",
        prep(lambda e: add_ref(e, sentences=[_sent(990002, "   ")])),
        reject=("expression", "empty_expression"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco",
        "ref names the wrong image for its box",
        prep(lambda e: add_ref(e, image_id=777)),
        reject=("expression", "image_mismatch"),
        delta={"expression": 1},
    ),
    Case(
        "refcoco",
        "gigantic sentence is kept whole",
        prep(lambda e: add_ref(e, sentences=[_sent(990003, "big " * (GIANT // 4))])),
        kept=lambda ws: _has(ws, "SELECT count(*) FROM samples WHERE length(prompt_text) >= ?", GIANT - 4),
        delta={"expression": 1},
    ),
    Case(
        "refcoco",
        "instances.json truncated",
        on(instances, truncate),
        error="not valid json",
        names="instances.json",
    ),
    Case(
        "refcocog",
        "instances.json not UTF-8",
        on(instances, non_utf8),
        error="not valid json",
        names="instances.json",
    ),
    Case(
        "refcoco",
        "instances.json without annotations",
        prep(lambda e: edit_json(instances(e), lambda d: d.pop("annotations"))),
        error="no 'annotations' list",
        names="instances.json",
    ),
    Case(
        "refcoco",
        "referred box is NaN",
        prep(lambda e: _edit_ann_of_first_ref(e, lambda a: a.update(bbox=[float("nan"), 1, 2, 3]))),
        reject=("object", "bad_box"),
    ),
    Case(
        "refcoco+",
        "referred box has strings",
        prep(lambda e: _edit_ann_of_first_ref(e, lambda a: a.update(bbox=["1", "2", "3", "4"]))),
        reject=("object", "bad_box"),
    ),
    Case(
        "refcocog",
        "referred box has negative width",
        prep(lambda e: _edit_ann_of_first_ref(e, lambda a: a.update(bbox=[50, 50, -20, 10]))),
        reject=("object", "degenerate_box"),
    ),
    Case(
        "refcoco", "referred image missing", on(_image_of_ref, Path.unlink), reject=("image", "missing_image")
    ),
    Case(
        "refcoco",
        "referred image is a directory",
        on(_image_of_ref, make_dir),
        reject=("image", "missing_image"),
    ),
    Case(
        "refcoco",
        "referred image corrupt and no size in the json",
        _then(on(_image_of_ref, corrupt_image), prep(_drop_size_of_first_ref_image)),
        reject=("image", "unreadable_image"),
    ),
    # ---- coda
    Case(
        "coda",
        "annotations.json truncated",
        on(coda_json, truncate),
        error="not valid json",
        names="annotations.json",
    ),
    Case(
        "coda", "annotations.json empty", on(coda_json, empty), error="empty file", names="annotations.json"
    ),
    Case(
        "coda",
        "annotations.json is a directory",
        on(coda_json, make_dir),
        error="is a directory",
        names="annotations.json",
    ),
    Case(
        "coda",
        "annotations.json missing",
        on(coda_json, Path.unlink),
        error="no annotations.json",
        names="val",
    ),
    Case(
        "coda",
        "annotations.json not UTF-8",
        on(coda_json, non_utf8),
        error="not valid json",
        names="annotations.json",
    ),
    Case(
        "coda",
        "top level is a list",
        prep(lambda e: coda_json(e).write_text("[1, 2]")),
        error="expected a COCO json object",
        names="annotations.json",
    ),
    Case(
        "coda",
        "images is not a list",
        prep(lambda e: edit_json(coda_json(e), lambda d: d.update(images={"a": 1}))),
        error="no 'images' list",
        names="annotations.json",
    ),
    Case(
        "coda",
        "box NaN",
        coda_add_ann(bbox=[float("nan"), 10, 20, 20]),
        reject=("object", "bad_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box Infinity",
        coda_add_ann(bbox=[10, 10, float("inf"), 20]),
        reject=("object", "bad_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box negative height",
        coda_add_ann(bbox=[10, 10, 20, -5]),
        reject=("object", "degenerate_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box zero width",
        coda_add_ann(bbox=[10, 10, 0, 5]),
        reject=("object", "degenerate_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box of three numbers",
        coda_add_ann(bbox=[10, 10, 20]),
        reject=("object", "bad_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box of strings",
        coda_add_ann(bbox="10,10,20,20"),
        reject=("object", "bad_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box outside the image",
        coda_add_ann(bbox=[5000, 5000, 20, 20]),
        reject=("object", "out_of_image"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "box 0.1 px wide",
        coda_add_ann(bbox=[10, 10, 0.1, 20]),
        reject=("object", "tiny_box"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "annotation without image_id",
        coda_add_ann(image_id=_DROP),
        reject=("object", "malformed_record"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "annotation of an unknown image",
        coda_add_ann(image_id=424242),
        reject=("object", "dangling_image"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "duplicate annotation id",
        coda_add_ann(id=1, bbox=[30, 30, 10, 10]),
        reject=("object", "duplicate_id"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "unknown category id",
        coda_add_ann(category_id=9999),
        reject=("object", "unknown_category"),
        delta={"object": 1},
    ),
    Case(
        "coda",
        "same box twice",
        _then(coda_add_ann(id=90001, bbox=[30, 30, 10, 10]), coda_add_ann(id=90002, bbox=[30, 30, 10, 10])),
        reject=("object", "duplicate_box"),
        delta={"object": 2},
    ),
    Case(
        "coda",
        "duplicate image id",
        coda_add_image(lambda d: dict(d["images"][0], file_name="0001.jpg")),
        reject=("image", "duplicate_id"),
    ),
    Case(
        "coda",
        "image record is a string",
        coda_add_image(lambda d: "0001.jpg"),
        reject=("image", "malformed_record"),
    ),
    Case(
        "coda",
        "image width 0",
        coda_add_image(lambda d: dict(d["images"][0], id=777, width=0)),
        reject=("image", "bad_size"),
    ),
    Case("coda", "image file missing", on(coda_first_image, Path.unlink), reject=("image", "missing_image")),
    Case(
        "coda", "image file is a directory", on(coda_first_image, make_dir), reject=("image", "missing_image")
    ),
    Case(
        "coda",
        "image corrupt, no size in the json",
        _then(on(coda_first_image, corrupt_image), prep(coda_drop_first_size)),
        reject=("image", "unreadable_image"),
    ),
    Case(
        "coda",
        "gigantic file name",
        coda_add_image(lambda d: dict(d["images"][0], id=778, file_name="x" * GIANT + ".jpg")),
        reject=("image", "missing_image"),
    ),
    Case(
        "coda",
        "gigantic category name is kept",
        prep(lambda e: edit_json(coda_json(e), _giant_category)),
        kept=lambda ws: _has(ws, "SELECT count(*) FROM objects WHERE length(category) >= ?", GIANT),
    ),
    # ---- bdd100k: det_20 (train) and 2018 (val)
    Case(
        "bdd100k-train",
        "labels truncated",
        on(_json_path, truncate),
        error="not valid json",
        names="det_train.json",
    ),
    Case(
        "bdd100k-val",
        "labels empty",
        on(_json_path, empty),
        error="empty file",
        names="bdd100k_labels_images_val.json",
    ),
    Case(
        "bdd100k-train",
        "labels file is a directory",
        on(_json_path, make_dir),
        error="is a directory",
        names="det_train.json",
    ),
    Case(
        "bdd100k-val",
        "labels not UTF-8",
        on(_json_path, non_utf8),
        error="not valid json",
        names="bdd100k_labels_images_val.json",
    ),
    Case(
        "bdd100k-train",
        "top level is an object without frames",
        prep(lambda e: e["ann"].write_text('{"config": {}}')),
        error="expected a list of frames",
        names="det_train.json",
    ),
    Case(
        "bdd100k-train",
        "frame is a number",
        prep(lambda e: edit_json(e["ann"], lambda d: d.append(17))),
        reject=("image", "malformed_record"),
        delta={"image": 1},
    ),
    Case(
        "bdd100k-val",
        "frame without a name",
        prep(lambda e: edit_json(e["ann"], lambda d: d[0].pop("name"))),
        reject=("image", "malformed_record"),
    ),
    Case(
        "bdd100k-train",
        "labels is a string",
        prep(
            lambda e: edit_json(e["ann"], lambda d: d[0].update(labels="car")),
            delta=lambda e: {"object": 1 - bdd_n_labels(e)},
        ),
        reject=("object", "malformed_record"),
    ),
    Case(
        "bdd100k-train",
        "box2d NaN (as Python's json writes it)",
        bdd_add_label(box2d={"x1": float("nan"), "y1": 1, "x2": 5, "y2": 9}),
        reject=("object", "bad_box"),
    ),
    Case("bdd100k-val", "box2d is a list", bdd_add_label(box2d=[1, 2, 3, 4]), reject=("object", "bad_box")),
    Case(
        "bdd100k-train",
        "box2d without y2",
        bdd_add_label(box2d={"x1": 1, "y1": 2, "x2": 30}),
        reject=("object", "bad_box"),
    ),
    Case(
        "bdd100k-val",
        "box2d reversed",
        bdd_add_label(box2d={"x1": 60, "y1": 60, "x2": 10, "y2": 10}),
        reject=("object", "degenerate_box"),
    ),
    Case(
        "bdd100k-train",
        "unknown category",
        bdd_add_label(category="spaceship"),
        reject=("object", "unknown_category"),
    ),
    Case(
        "bdd100k-val",
        "category is a number",
        bdd_add_label(category=7),
        reject=("object", "malformed_record"),
    ),
    Case(
        "bdd100k-train",
        "repeated frame name",
        prep(
            lambda e: edit_json(e["ann"], lambda d: d.append(d[0])),
            delta=lambda e: {"image": 1, "object": bdd_n_labels(e)},
        ),
        reject=("image", "duplicate_id"),
    ),
    Case("bdd100k-val", "image missing", on(bdd_first_image, Path.unlink), reject=("image", "missing_image")),
    Case(
        "bdd100k-train",
        "image corrupt (labels carry no size)",
        on(bdd_first_image, corrupt_image),
        reject=("image", "unreadable_image"),
    ),
    # ---- cctsdb: VOC XML
    Case(
        "cctsdb",
        "XML truncated",
        on(cct_xml, truncate, delta=lambda e: {"object": -cct_objects(cct_xml(e))}),
        reject=("image", "malformed_xml"),
    ),
    Case(
        "cctsdb",
        "XML empty",
        on(cct_xml, empty, delta=lambda e: {"object": -cct_objects(cct_xml(e))}),
        reject=("image", "malformed_xml"),
    ),
    Case(
        "cctsdb",
        "XML not UTF-8",
        cct_add_xml(text=b"<annotation><filename>\xff\xfe.png</filename></annotation>"),
        reject=("image", "malformed_xml"),
    ),
    Case(
        "cctsdb",
        "XML of another kind",
        cct_add_xml(text="<svg><rect/></svg>"),
        reject=("image", "malformed_xml"),
    ),
    Case("cctsdb", "XML box not a number", cct_add_xml(x1="left"), reject=("object", "bad_box")),
    Case("cctsdb", "XML box nan", cct_add_xml(y2="nan"), reject=("object", "bad_box")),
    Case("cctsdb", "XML box reversed", cct_add_xml(x1="50", x2="20"), reject=("object", "degenerate_box")),
    Case(
        "cctsdb", "XML unknown class", cct_add_xml(cls="speed camera"), reject=("object", "unknown_category")
    ),
    Case("cctsdb", "XML image missing", cct_add_xml(name="nowhere.png"), reject=("image", "missing_image")),
    Case(
        "cctsdb",
        "XML/ holds no .xml",
        prep(lambda e: [p.unlink() for p in (e["root"] / "XML").glob("*.xml")]),
        error="no XML/ folder with .xml files",
        names="cctsdb",
    ),
    # ---- cctsdb: TXT
    Case(
        "cctsdb",
        "TXT line of five fields",
        cct_txt("00000.png;1;2;3;warning"),
        reject=("object", "malformed_line"),
        base=as_txt,
    ),
    Case(
        "cctsdb",
        "TXT coordinate not a number",
        cct_txt("00000.png;1;2;x;9;warning"),
        reject=("object", "malformed_line"),
        base=as_txt,
    ),
    Case(
        "cctsdb",
        "TXT box reversed",
        cct_txt("00000.png;40;40;10;10;warning"),
        reject=("object", "degenerate_box"),
        base=as_txt,
    ),
    Case(
        "cctsdb",
        "TXT unknown class",
        cct_txt("00000.png;10;10;40;40;stop"),
        reject=("object", "unknown_category"),
        base=as_txt,
    ),
    Case(
        "cctsdb",
        "TXT image missing",
        cct_txt("gone.png;10;10;40;40;warning", images=1),
        reject=("image", "missing_image"),
        base=as_txt,
    ),
    Case(
        "cctsdb",
        "TXT binary garbage",
        cct_txt(then=lambda p, e: _garbage(p) or {"args": ["cctsdb", "--ann", str(p), "--split", "train"]}),
        error="not a text file",
        names="labels.txt",
        base=as_txt,
    ),
    Case(
        "cctsdb",
        "--ann is a folder without XML",
        lambda root, e: (
            (e["root"] / "empty").mkdir() or {"args": ["cctsdb", "--ann", str(e["root"] / "empty")]}
        ),
        error="folder holds no .xml files",
        names="empty",
    ),
    # ---- vlmr1-jsonl
    Case("vlmr1-jsonl", "line truncated", vl_add(vl_line()[:40]), reject=("expression", "invalid_json")),
    Case(
        "vlmr1-jsonl",
        "line not UTF-8",
        vl_add(b'{"id": 1, "image": "\xff\xfe"}'),
        reject=("expression", "invalid_json"),
    ),
    Case("vlmr1-jsonl", "line is a list", vl_add("[1, 2, 3]"), reject=("expression", "malformed_record")),
    Case(
        "vlmr1-jsonl",
        "line without image",
        vl_add(json.dumps({"id": 5, "conversations": []})),
        reject=("expression", "malformed_record"),
    ),
    Case(
        "vlmr1-jsonl",
        "image is a number",
        vl_add(vl_line(image=12)),
        reject=("expression", "malformed_record"),
    ),
    Case(
        "vlmr1-jsonl",
        "no answer turn",
        vl_add(json.dumps({"id": 6, "image": "a.jpg", "conversations": [{"from": "human", "value": "x"}]})),
        reject=("expression", "malformed_record"),
    ),
    Case(
        "vlmr1-jsonl",
        "two boxes in the answer",
        vl_add(vl_line(answer="[1, 2, 30, 40] and [5, 6, 70, 80]")),
        reject=("expression", "multiple_boxes"),
    ),
    Case(
        "vlmr1-jsonl",
        "0-1000 normalised box",
        vl_add(vl_line(answer="<box>[[10, 10, 400, 400]]</box>")),
        reject=("expression", "normalised_box"),
    ),
    Case(
        "vlmr1-jsonl",
        "NaN box",
        vl_add(vl_line(answer="[nan, 1, 2, 3]")),
        reject=("expression", "unparseable_box"),
    ),
    Case(
        "vlmr1-jsonl",
        "two images",
        vl_add(vl_line(image=["a.jpg", "b.jpg"])),
        reject=("expression", "multi_image"),
    ),
    Case(
        "vlmr1-jsonl",
        "reversed box",
        vl_add(vl_line(answer="[40, 40, 10, 10]"), objects=1),
        reject=("object", "degenerate_box"),
    ),
    Case(
        "vlmr1-jsonl",
        "image file missing",
        vl_add(vl_line(image="gone.jpg"), images=1, objects=1),
        reject=("image", "missing_image"),
    ),
    Case(
        "vlmr1-jsonl",
        "gigantic line without a box",
        vl_add(vl_line(answer="x" * GIANT)),
        reject=("expression", "unparseable_box"),
    ),
    Case("vlmr1-jsonl", "empty file", on(_json_path, empty), error="empty file", names="rec_val.jsonl"),
    Case(
        "vlmr1-jsonl",
        "file is a directory",
        on(_json_path, make_dir),
        error="is a directory",
        names="rec_val.jsonl",
    ),
    # ---- lmms-parquet
    Case(
        "lmms-parquet",
        "parquet truncated",
        on(_json_path, truncate),
        error="not a readable parquet file",
        names="val-00000-of-00001.parquet",
    ),
    Case(
        "lmms-parquet",
        "parquet empty",
        on(_json_path, empty),
        error="not a readable parquet file",
        names="val-00000-of-00001.parquet",
    ),
    Case(
        "lmms-parquet",
        "parquet is a directory",
        on(_json_path, make_dir),
        error="is a directory",
        names="val-00000-of-00001.parquet",
    ),
    Case(
        "lmms-parquet",
        "no bbox column",
        prep(lambda e: pq.write_table(pq.read_table(e["ann"]).drop(["bbox"]), e["ann"])),
        error="no column(s) bbox",
        names="val-00000-of-00001.parquet",
    ),
    Case(
        "lmms-parquet",
        "row without image bytes",
        lmms_edit(lmms_add(image={"bytes": b"", "path": "x.jpg"})),
        reject=("expression", "missing_image_bytes"),
    ),
    Case(
        "lmms-parquet",
        "bbox of three numbers",
        lmms_edit(lmms_add(bbox=[1.0, 2.0, 3.0])),
        reject=("expression", "unparseable_box"),
    ),
    Case(
        "lmms-parquet",
        "bbox NaN",
        lmms_edit(lmms_add(False, bbox=[float("nan"), 2.0, 3.0, 4.0], file_name="nanbox.jpg")),
        reject=("object", "bad_box"),
    ),
    Case(
        "lmms-parquet",
        "no expression",
        lmms_edit(lmms_add(answer=[])),
        reject=("expression", "no_expression"),
    ),
    Case(
        "lmms-parquet",
        "answer column of numbers",  # every row rejected: nothing may be written
        lmms_edit(
            lambda rows: [r.update(answer=len(r["answer"])) for r in rows] and None,
            schema_fn=lambda s: s.set(s.get_field_index("answer"), pa.field("answer", pa.int64())),
        ),
        error="no usable record",
        names="val-00000-of-00001.parquet",
    ),
    Case(
        "lmms-parquet",
        "duplicate question_id",
        lmms_edit(lambda rows: rows.append(dict(rows[0])) or {"expression": len(rows[0]["answer"])}),
        reject=("expression", "duplicate_id"),
    ),
    Case(
        "lmms-parquet",
        "corrupt image bytes",
        lmms_edit(
            lmms_add(False, image={"bytes": b"GIF89a garbage", "path": "bad.gif"}, file_name="bad.gif")
        ),
        reject=("image", "unreadable_image"),
    ),
]


# ----------------------------------------------------------------------------------------------


def _garbage(path: Path) -> None:
    path.write_bytes(b"\x80\xff\x00\xfe" * 64)  # neither UTF-8 nor GB18030


def _giant_category(d: dict) -> None:
    next(c for c in d["categories"] if c["id"] == 3)["name"] = "c" * GIANT


def _has(ws: Path, sql: str, *params) -> None:
    assert db(ws, sql, list(params))[0][0] >= 1


@pytest.fixture(scope="module")
def baseline(synth_data, tmp_path_factory):
    """Counts of the clean conversion of an entry (after the case's ``base``), computed once."""
    cache: dict[tuple, dict] = {}

    def get(case: Case) -> dict:
        key = (case.entry, case.base)
        if key not in cache:
            tmp = tmp_path_factory.mktemp("baseline")
            shutil.copytree(synth_data, tmp / "data", symlinks=True)
            e = entries(tmp / "data")[case.entry]
            if case.base is not None:
                case.base(tmp / "data", e)
            res = curate("convert", *entry_args(e), "-w", tmp / "ws")
            assert res.exit_code == 0, res.output
            cache[key] = convert_counts(tmp / "ws", e["dataset"])
        return cache[key]

    return get


def test_the_corpus_is_large_and_covers_every_format():
    assert len(CASES) >= 40
    assert {c.entry for c in CASES} == set(entries(Path("x")))
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_annotation(case: Case, data, tmp_path, baseline):
    e = entries(data)[case.entry]
    if case.base is not None:
        case.base(data, e)
    got = case.mutate(data, e) or {}
    ws = tmp_path / "ws"
    res = curate("convert", *(got.get("args") or entry_args(e)), "-w", ws)
    if case.error is not None:
        assert_one_line_error(res, case.error, case.names or "")
        assert not (ws / "parquet").exists() and not (ws / "curate.duckdb").exists()  # nothing written
        return
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    counts = convert_counts(ws, e["dataset"])  # in = out + rejected, rejects rows = rejected
    if case.delta is not None:  # nothing lost on the way: records in = clean records in + added
        delta = {**case.delta, **got.get("delta", {})}
        for kind, (n_in, _, _) in baseline(case).items():
            assert counts[kind][0] == n_in + delta.get(kind, 0), (kind, counts, delta)
    rejects = db(ws, "SELECT kind, reason, record_key, detail FROM rejects WHERE dataset = ?", [e["dataset"]])
    assert all(key and len(detail) <= 2000 for _, _, key, detail in rejects)  # each names its record
    if case.reject is not None:
        assert case.reject in {(k, r) for k, r, _, _ in rejects}, sorted({(k, r) for k, r, _, _ in rejects})
    if case.kept is not None:
        case.kept(ws)
