"""The format-independent half of every conversion: validate, clip, deduplicate, build samples.

A reader (one module per source format) only translates the publisher's file into raw rows in a
``Collector``: images, objects (boxes already xyxy pixels of the original image, not yet checked)
and human expressions. Every keep-or-reject decision is made here, once, vectorised with polars
(a 1.2M-box BDD100K file validates in a second or two). The rules, in the order they are tried
(the first failing one names the reject), are the table "Validation rules" in docs/curation.md; each
rejected row keeps its raw record. Before anything is written, every kind must balance:
records in = records out + records rejected.

Over 500 lines because every keep-or-reject rule of every format lives here once, in the order of
the validation table, with the balance check that counts them.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

import data_schemas as ds
from core.errors import CurateError
from curate import features


class ConvertError(CurateError):
    """A whole input is unusable (unreadable, wrong shape): reported as one line, no traceback."""


@dataclass(frozen=True)
class ConvertOptions:
    min_overlap: float = 0.5  # keep (clipped) a border-crossing box if this share of it is inside
    min_side: float = 1.0  # smallest width/height in pixels after clipping
    check_images: bool = True  # stat every image file (and read sizes the labels lack)
    templated: bool = True  # detection datasets: also emit templated ``rec`` samples
    image_size: tuple[float, float] | None = None  # (w, h) of every image whose labels lack a size
    # --category-map: source name -> project category, or IGNORE (the class becomes ignored_category)
    category_map: dict[str, str] | None = None

    def as_json(self) -> str:
        return json.dumps(self.__dict__, sort_keys=True)


IGNORE = "ignore"  # a category-map value: drop that class as counted rejects

IMAGE_COLS = ("source", "source_id", "split", "file_name", "width", "height", "weather", "timeofday", "scene")
OBJECT_COLS = (
    "source",
    "source_id",
    "image_source_id",
    "category",
    "source_category",  # the source's own name or id, kept for the reject's detail
    "x1",
    "y1",
    "x2",
    "y2",
    "iscrowd",
    "occluded",
    "truncated",
    "corner_case",
    "ignored",
)
EXPR_COLS = ("source", "source_id", "image_source_id", "object_source_id", "text", "split")

_RAW_TYPES: dict[str, pl.DataType] = {
    "source": pl.String,
    "source_id": pl.String,
    "image_source_id": pl.String,
    "object_source_id": pl.String,
    "split": pl.String,
    "file_name": pl.String,
    "width": pl.Float64,
    "height": pl.Float64,
    "weather": pl.String,
    "timeofday": pl.String,
    "scene": pl.String,
    "category": pl.String,
    "source_category": pl.String,
    "x1": pl.Float64,
    "y1": pl.Float64,
    "x2": pl.Float64,
    "y2": pl.Float64,
    "iscrowd": pl.Boolean,
    "occluded": pl.Boolean,
    "truncated": pl.Boolean,
    "corner_case": pl.Boolean,
    "ignored": pl.Boolean,
    "text": pl.String,
}


class Collector:
    """Column-wise buffers a reader appends raw records to (plain lists: the fastest append).

    Readers may append to ``images[col]`` / ``objects[col]`` lists directly in hot loops, as long as
    every column of a kind grows by one per record. ``reject`` records a row the reader itself could
    not interpret (wrong types, missing keys); it counts as an input record of that kind.
    """

    def __init__(self, dataset: str, image_root: Path):
        if image_root is None:  # a reader bug, not the user's: say so instead of a TypeError later
            raise TypeError(f"{dataset}: Collector needs an image root")
        self.dataset = dataset
        self.image_root = Path(image_root)
        self.images: dict[str, list] = {c: [] for c in IMAGE_COLS}
        self.objects: dict[str, list] = {c: [] for c in OBJECT_COLS}
        self.exprs: dict[str, list] = {c: [] for c in EXPR_COLS}
        self.rejects: list[dict[str, Any]] = []
        self.notes: Counter[str] = Counter()  # informational counts (e.g. labels without box2d)
        self.messages: list[str] = []  # lines for the user: which file was read, fallbacks taken

    def rename(self, name: str) -> None:
        """Land the rows under another dataset name (``--name``), the rejects already made included."""
        self.dataset = name
        for r in self.rejects:
            r["dataset"] = name

    def add_image(self, **row: Any) -> None:
        for c in IMAGE_COLS:
            self.images[c].append(row.get(c))

    def add_object(self, **row: Any) -> None:
        for c in OBJECT_COLS:
            self.objects[c].append(row.get(c))

    def add_expr(self, **row: Any) -> None:
        for c in EXPR_COLS:
            self.exprs[c].append(row.get(c))

    def reject(self, kind: str, source: str, key: Any, reason: str, detail: Any, split: str | None = None):
        if not isinstance(detail, str):
            detail = _json(detail)
        self.rejects.append(
            dict(
                dataset=self.dataset,
                split=split,
                source=source,
                record_key=str(key),
                kind=kind,
                reason=reason,
                detail=detail[:2000],
            )
        )

    def frame(self, kind: str) -> pl.DataFrame:
        cols = {"image": self.images, "object": self.objects, "expression": self.exprs}[kind]
        return pl.DataFrame({c: pl.Series(c, v, dtype=_RAW_TYPES[c], strict=False) for c, v in cols.items()})


def _json(obj: Any) -> str:
    return json.dumps(obj, default=str, ensure_ascii=False)


@dataclass
class ConvertResult:
    dataset: str
    images: pa.Table
    objects: pa.Table
    samples: pa.Table
    rejects: pa.Table
    counts: dict[str, dict[str, int]]  # kind -> {"in", "out", "rejected"}
    by_reason: dict[str, dict[str, int]]  # kind -> reason -> count
    notes: dict[str, int] = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)  # the annotation files read
    messages: list[str] = field(default_factory=list)
    options: ConvertOptions | None = None  # what the conversion ran with (--image-size included)
    # the source's name (or id) -> its boxes rejected unknown_category
    unknown_categories: dict[str, int] = field(default_factory=dict)
    format: str = ""  # the reader (``curate convert FORMAT``); ``dataset`` is the name rows land under

    @property
    def usable(self) -> bool:
        """Whether any record was kept: a conversion that keeps nothing must never be written."""
        return any(c["out"] for k, c in self.counts.items() if k in ("image", "object", "expression"))

    @property
    def splits(self) -> list[str]:
        return sorted(
            set(self.images.column("split").to_pylist()) | set(self.samples.column("split").to_pylist())
        )


# ----------------------------------------------------------------------------------------------
# images


def _lexical_escape(col: str) -> pl.Expr:
    name = pl.col(col)
    return (
        name.is_null()
        | (name.str.strip_chars() == "")
        | name.str.starts_with("/")
        | name.str.starts_with("\\")
        | name.str.contains(r"^[A-Za-z]:")
        | name.str.contains(r"(^|[\\/])\.\.([\\/]|$)")
        | name.str.contains("\x00", literal=True)
    )


def resolve_inside(root: Path, name: str) -> Path | None:
    """The real path of ``root/name`` if it stays inside ``root`` (symlinks resolved), else None."""
    root_real = os.path.realpath(root)
    path = os.path.realpath(os.path.join(root_real, name))
    if path != root_real and not path.startswith(root_real + os.sep):
        return None
    return Path(path)


def _is_file(path: Path) -> bool:
    """``path.is_file()``, False also where the name cannot even be looked up (too long, ...)."""
    try:
        return path.is_file()
    except OSError:
        return False


def read_image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the image header, or None if it cannot be decoded."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError, ValueError):
        return None


def _validate_images(raw: pl.DataFrame, root: Path, opts: ConvertOptions) -> pl.DataFrame:
    if opts.image_size is not None:  # --image-size: for every image whose labels lack a size
        w, h = opts.image_size
        raw = raw.with_columns(pl.col("width").fill_null(float(w)), pl.col("height").fill_null(float(h)))
    df = raw.with_row_index("_row").with_columns(
        pl.when(~pl.col("source_id").is_first_distinct())  # the same duplicate rule as objects
        .then(pl.lit("duplicate_id"))
        .when(_lexical_escape("file_name"))
        .then(pl.lit("path_escape"))
        .otherwise(pl.lit(None, pl.String))
        .alias("reason")
    )
    need_size = pl.col("width").is_null() | pl.col("height").is_null()
    if opts.check_images or df.filter(need_size & pl.col("reason").is_null()).height:
        reasons = df["reason"].to_list()
        widths, heights = df["width"].to_list(), df["height"].to_list()
        for i, (name, reason) in enumerate(zip(df["file_name"].to_list(), reasons, strict=True)):
            if reason is not None:
                continue
            missing_size = widths[i] is None or heights[i] is None
            if not (opts.check_images or missing_size):
                continue
            path = resolve_inside(root, name)
            if path is None:
                reasons[i] = "path_escape"
            elif not _is_file(path):
                reasons[i] = "missing_image" if opts.check_images else "missing_size"
            elif missing_size:
                size = read_image_size(path)
                if size is None:
                    reasons[i] = "unreadable_image"
                else:
                    widths[i], heights[i] = float(size[0]), float(size[1])
        df = df.with_columns(
            pl.Series("reason", reasons, dtype=pl.String),
            pl.Series("width", widths, dtype=pl.Float64),
            pl.Series("height", heights, dtype=pl.Float64),
        )
    bad_size = (
        ~(pl.col("width").is_finite() & pl.col("height").is_finite())
        | (pl.col("width") <= 0)
        | (pl.col("height") <= 0)
    )
    return df.with_columns(
        pl.when(pl.col("reason").is_not_null())
        .then(pl.col("reason"))
        .when(pl.col("width").is_null() | pl.col("height").is_null())
        .then(pl.lit("missing_size"))
        .when(bad_size)
        .then(pl.lit("bad_size"))
        .otherwise(None)
        .alias("reason")
    )


# ----------------------------------------------------------------------------------------------
# objects


def _validate_objects(raw: pl.DataFrame, images: pl.DataFrame, opts: ConvertOptions) -> pl.DataFrame:
    img = images.select(
        pl.col("source_id").alias("image_source_id"),
        pl.col("reason").alias("_img_reason"),
        pl.col("width").alias("_W"),
        pl.col("height").alias("_H"),
        pl.col("_row").alias("_img_row"),
        pl.col("split"),
    ).filter(pl.col("image_source_id").is_first_distinct())
    df = raw.with_row_index("_row")
    # readers that have no per-object id get a per-image index, so ids are always present
    df = df.with_columns(
        pl.coalesce(pl.col("source_id"), pl.col("_row").cast(pl.String)).alias("source_id")
    ).join(img, on="image_source_id", how="left", maintain_order="left")
    x1, y1, x2, y2 = (pl.col(c) for c in ("x1", "y1", "x2", "y2"))
    finite = pl.all_horizontal([c.is_not_null() & c.is_finite() for c in (x1, y1, x2, y2)])
    cx1, cy1 = pl.max_horizontal(x1, 0.0), pl.max_horizontal(y1, 0.0)
    cx2, cy2 = pl.min_horizontal(x2, pl.col("_W")), pl.min_horizontal(y2, pl.col("_H"))
    area = (x2 - x1) * (y2 - y1)
    inside = (cx2 - cx1).clip(lower_bound=0) * (cy2 - cy1).clip(lower_bound=0)
    df = df.with_columns(cx1.alias("_cx1"), cy1.alias("_cy1"), cx2.alias("_cx2"), cy2.alias("_cy2"))
    dup_id = ~pl.col("source_id").is_first_distinct()
    df = df.with_columns(
        pl.when(pl.col("_img_row").is_null())
        .then(pl.lit("dangling_image"))
        .when(pl.col("_img_reason").is_not_null())
        .then(pl.lit("image_rejected"))
        .when(dup_id)
        .then(pl.lit("duplicate_id"))
        .when(pl.col("_ignored"))
        .then(pl.lit("ignored_category"))
        .when(pl.col("category").is_null() | (pl.col("category") == ""))
        .then(pl.lit("unknown_category"))
        .when(~finite)
        .then(pl.lit("bad_box"))
        .when((x2 <= x1) | (y2 <= y1))
        .then(pl.lit("degenerate_box"))
        .when(inside < opts.min_overlap * area)
        .then(pl.lit("out_of_image"))
        .when(
            ((pl.col("_cx2") - pl.col("_cx1")) < opts.min_side)
            | ((pl.col("_cy2") - pl.col("_cy1")) < opts.min_side)
        )
        .then(pl.lit("tiny_box"))
        .otherwise(None)
        .alias("reason")
    )
    # exact duplicate boxes, among rows that passed every other rule (rejected rows key to null)
    key = [pl.col("image_source_id"), pl.col("category")] + [
        (pl.col(c) * 100).round(0) for c in ("_cx1", "_cy1", "_cx2", "_cy2")
    ]
    ok = pl.col("reason").is_null()
    return df.with_columns(
        pl.when(ok & ~pl.when(ok).then(pl.struct(key)).is_first_distinct())
        .then(pl.lit("duplicate_box"))
        .otherwise(pl.col("reason"))
        .alias("reason")
    )


def map_categories(raw: pl.DataFrame, cmap: dict[str, str] | None) -> tuple[pl.DataFrame, list[str]]:
    """``--category-map`` over the raw objects: the source's own name (else the reader's category)
    looked up in ``cmap`` becomes the category, or marks the row ``_ignored``. Also returns the map's
    keys that matched no object (a misspelt key should not pass unseen)."""
    if not cmap:
        return raw.with_columns(pl.lit(False).alias("_ignored")), []
    src = pl.col("source_category").str.strip_chars().str.to_lowercase().str.replace_all(r"\s+", " ")
    mapped = pl.coalesce(
        *(e.replace_strict(cmap, default=None, return_dtype=pl.String) for e in (src, pl.col("category")))
    )
    df = raw.with_columns(mapped.alias("_mapped"))
    seen = set(df.select(src).to_series().to_list()) | set(df["category"].to_list())
    unmatched = sorted(set(cmap) - seen)
    df = df.with_columns(
        pl.when(pl.col("_mapped").is_not_null() & (pl.col("_mapped") != IGNORE))
        .then(pl.col("_mapped"))
        .otherwise(pl.col("category"))
        .alias("category"),
        (pl.col("_mapped") == IGNORE).fill_null(False).alias("_ignored"),
    ).drop("_mapped")
    return df, unmatched


def _validate_exprs(raw: pl.DataFrame, objects: pl.DataFrame) -> pl.DataFrame:
    obj = objects.select(
        pl.col("image_source_id").alias("_obj_image"),
        pl.col("source_id").alias("object_source_id"),
        pl.col("reason").alias("_obj_reason"),
        pl.col("_row").alias("_obj_row"),
    )
    if raw.height == 0:  # detection datasets: nothing to join
        return raw.with_row_index("_row").with_columns(pl.lit(None, pl.String).alias("reason"))
    obj = obj.filter(pl.col("object_source_id").is_first_distinct())
    df = raw.with_row_index("_row").join(obj, on="object_source_id", how="left", maintain_order="left")
    dup_id = ~pl.col("source_id").is_first_distinct()
    return df.with_columns(
        pl.when(pl.col("_obj_row").is_null())
        .then(pl.lit("dangling_object"))
        .when(pl.col("_obj_reason").is_not_null())
        .then(pl.lit("object_rejected"))
        .when(dup_id)
        .then(pl.lit("duplicate_id"))
        .when(pl.col("text").is_null() | (pl.col("text").str.strip_chars() == ""))
        .then(pl.lit("empty_expression"))
        .otherwise(None)
        .alias("reason")
    )


def _rejects_of(df: pl.DataFrame, dataset: str, kind: str, key: str, cols: tuple[str, ...]) -> pl.DataFrame:
    bad = df.filter(pl.col("reason").is_not_null())
    split = bad["split"] if "split" in bad.columns else pl.Series("split", [None] * bad.height, pl.String)
    return pl.DataFrame(
        {
            "dataset": pl.Series([dataset] * bad.height, dtype=pl.String),
            "split": split.cast(pl.String),
            "source": bad["source"].fill_null(""),
            "record_key": bad[key].cast(pl.String).fill_null(""),
            "kind": pl.Series([kind] * bad.height, dtype=pl.String),
            "reason": bad["reason"],
            "detail": bad.select(pl.struct([c for c in cols if c in bad.columns]).struct.json_encode())
            .to_series()
            .str.slice(0, 2000),
        }
    )


# ----------------------------------------------------------------------------------------------
# the whole conversion


def stable_id(*parts: Any) -> str:
    return hashlib.sha1("\x1f".join(map(str, parts)).encode()).hexdigest()[:16]


def build(col: Collector, opts: ConvertOptions, detection: bool) -> ConvertResult:
    """Validate what a reader collected and build the four output tables (pure: no I/O but image
    headers when the labels lack sizes and ``check_images``)."""
    dataset = col.dataset
    raw_img, raw_obj, raw_expr = col.frame("image"), col.frame("object"), col.frame("expression")
    sources = sorted(
        {v for f in (raw_img, raw_obj, raw_expr) for v in f["source"].drop_nulls().unique().to_list()}
        | {r["source"] for r in col.rejects}
    )
    for buf in (col.images, col.objects, col.exprs):  # the Python lists are the peak-memory holders
        for v in buf.values():
            v.clear()

    raw_obj, unmatched = map_categories(raw_obj, opts.category_map)
    if unmatched:
        col.messages.append(f"--category-map: no box has the category {', '.join(unmatched)} (misspelt?)")
    img = _validate_images(raw_img, col.image_root, opts)
    obj = _validate_objects(raw_obj, img, opts)
    expr = _validate_exprs(raw_expr, obj)

    # ---- kept rows in output form
    images = img.filter(pl.col("reason").is_null()).select(
        (pl.lit(dataset + "/") + pl.col("split") + pl.lit("/") + pl.col("source_id")).alias("image_id"),
        pl.lit(dataset).alias("dataset"),
        "split",
        "file_name",
        pl.lit(str(col.image_root.resolve())).alias("image_root"),
        pl.col("width").round(0).cast(pl.Int32),
        pl.col("height").round(0).cast(pl.Int32),
        "weather",
        "timeofday",
        "scene",
        "source_id",
    )
    image_keys = images.select(
        pl.col("source_id").alias("image_source_id"),
        "image_id",
        "split",
        "width",
        "height",
        "weather",
        "timeofday",
    )
    objects = _output_objects(obj, image_keys, dataset)
    exprs = expr.filter(pl.col("reason").is_null()).select(
        "source_id", "object_source_id", "text", pl.col("split").alias("expr_split")
    )

    samples = features.build_samples(dataset, objects, exprs, detection=detection, templated=opts.templated)
    if detection and opts.templated:
        samples = _templates_over_visible_boxes(samples, objects, dataset)

    parts = [
        _rejects_of(img, dataset, "image", "source_id", IMAGE_COLS),
        _rejects_of(obj, dataset, "object", "source_id", OBJECT_COLS),
        _rejects_of(expr, dataset, "expression", "source_id", EXPR_COLS),
    ]
    if col.rejects:
        parts.insert(0, pl.DataFrame(col.rejects, schema={f.name: pl.String for f in ds.REJECTS}))
    rejects = pl.concat(parts, how="vertical")

    counts, by_reason = _counts(
        col, dataset, rejects, (("image", img, images), ("object", obj, objects), ("expression", expr, exprs))
    )
    return ConvertResult(
        dataset=dataset,
        images=ds.conform(images.to_arrow(), ds.IMAGES),
        objects=ds.conform(objects.to_arrow(), ds.OBJECTS),
        samples=ds.conform(samples.to_arrow(), ds.SAMPLES),
        rejects=ds.conform(rejects.to_arrow(), ds.REJECTS),
        counts=counts,
        by_reason=by_reason,
        notes=dict(col.notes),
        sources=sources,
        messages=list(col.messages),
        options=opts,
        unknown_categories=_unknown_categories(obj),
    )


def _output_objects(obj: pl.DataFrame, image_keys: pl.DataFrame, dataset: str) -> pl.DataFrame:
    """The kept boxes in output form (clipped box, area, ``clipped``), with their image's size and
    conditions carried for sample building (the schema drops them)."""
    return (
        obj.filter(pl.col("reason").is_null())
        .join(image_keys, on="image_source_id", how="left", maintain_order="left")
        .select(
            (pl.col("image_id") + pl.lit("#") + pl.col("source_id")).alias("object_id"),
            "image_id",
            pl.lit(dataset).alias("dataset"),
            "split",
            "category",
            pl.concat_arr(pl.col("_cx1"), pl.col("_cy1"), pl.col("_cx2"), pl.col("_cy2")).alias("bbox"),
            ((pl.col("_cx2") - pl.col("_cx1")) * (pl.col("_cy2") - pl.col("_cy1"))).alias("area"),
            pl.col("iscrowd").fill_null(False),
            "occluded",
            "truncated",
            "corner_case",
            pl.col("ignored").fill_null(False),
            (
                (pl.col("_cx1") != pl.col("x1"))
                | (pl.col("_cy1") != pl.col("y1"))
                | (pl.col("_cx2") != pl.col("x2"))
                | (pl.col("_cy2") != pl.col("y2"))
            ).alias("clipped"),
            "source_id",
            # carried for sample building, dropped by the schema
            "width",
            "height",
            "weather",
            "timeofday",
            pl.col("source_id").alias("object_source_id"),
        )
    )


def _counts(col: Collector, dataset: str, rejects: pl.DataFrame, kinds) -> tuple[dict, dict]:
    """Records in, out and rejected per kind (in = out + rejected, or nothing is written) and the
    rejects by reason; ``kinds``: (kind, validated frame, output frame)."""
    counts: dict[str, dict[str, int]] = {}
    by_reason: dict[str, dict[str, int]] = {}
    pre = Counter(r["kind"] for r in col.rejects)
    for kind, frame, out in kinds:
        n_rej = int(rejects.filter(pl.col("kind") == kind).height)
        counts[kind] = {"in": frame.height + pre.get(kind, 0), "out": out.height, "rejected": n_rej}
        c = counts[kind]
        if c["in"] != c["out"] + c["rejected"]:  # an accounting bug must never write output
            raise AssertionError(
                f"{dataset} {kind}: in {c['in']} != out {c['out']} + rejected {c['rejected']}"
            )
        by_reason[kind] = dict(
            Counter(rejects.filter(pl.col("kind") == kind)["reason"].to_list()).most_common()
        )
    for kind in set(pre) - set(counts):  # whole-file problems etc.
        n = int(rejects.filter(pl.col("kind") == kind).height)
        counts[kind] = {"in": n, "out": 0, "rejected": n}
        by_reason[kind] = dict(Counter(rejects.filter(pl.col("kind") == kind)["reason"].to_list()))

    return counts, by_reason


def _unknown_categories(obj: pl.DataFrame) -> dict[str, int]:
    """How many boxes of each source category (its name or id) were rejected ``unknown_category``."""
    unknown = obj.filter(pl.col("reason") == "unknown_category")
    names = unknown["source_category"].fill_null("(none)").to_list()
    return dict(Counter(names).most_common())


def _templates_over_visible_boxes(samples: pl.DataFrame, objects: pl.DataFrame, dataset: str) -> pl.DataFrame:
    """Templated ``rec`` samples chosen among every box a reader sees, not only the targets.

    ``build_samples`` picks a template ("the occluded pedestrian", "the car on the far left") among
    the target boxes, but a reader of it also sees the ignored ``other person`` or the crowd box
    beside it. In the (image, category) groups that hold such a box, the templated samples are built
    again with every box counted as a candidate, and kept only where their target is a real target;
    other groups (most) are untouched.
    """
    group = ["image_id", "category"]
    hidden = objects.filter(pl.col("ignored") | pl.col("iscrowd")).select(group).unique()
    if hidden.height == 0 or samples.height == 0:
        return samples
    affected = objects.join(hidden, on=group, how="semi", maintain_order="left")
    targets = affected.filter(~pl.col("ignored") & ~pl.col("iscrowd")).select("object_id")
    visible = affected.with_columns(pl.lit(False).alias("ignored"), pl.lit(False).alias("iscrowd"))
    no_exprs = pl.DataFrame(
        schema={
            "source_id": pl.String,
            "object_source_id": pl.String,
            "text": pl.String,
            "expr_split": pl.String,
        }
    )
    templated = (pl.col("task") == "rec") & (pl.col("expr_source") == "template")
    redone = (
        features.build_samples(dataset, visible, no_exprs, detection=True)
        .filter(templated)
        .filter(pl.col("object_ids").list.first().is_in(targets["object_id"].implode()))
    )
    in_affected = pl.struct(group).is_in(hidden.select(pl.struct(group)).to_series().implode())
    kept = samples.filter(~(templated & in_affected))
    return pl.concat([kept, redone.select(kept.columns)], how="vertical")
