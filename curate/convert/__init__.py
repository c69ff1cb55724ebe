"""`curate convert`: one reader per source format, one shared validation core (``core``).

A reader takes ``(root, images, split, ann, split_by)`` and returns a ``Collector`` of raw rows;
``convert`` validates them and ``write`` stores the result in the workspace. ``write`` refuses a
conversion that kept no record at all (a placeholder file, every image missing): it would replace
the dataset's earlier rows with nothing.

Names. A conversion's rows land under a *name*, the ``dataset`` column of every table (and of ids,
``<name>/<split>/<source id>``), so score, tier, manifest and eval select them as any dataset.
The name defaults to the format's dataset (``coda``), except for an ``--ann`` file of a generic
format (any COCO json read as ``coda``, any Scalabel json read as ``bdd100k``) whose file name is not
the publisher's own (``annotations.json``, ``det_val.json``): that file is another dataset, named
after its file (``mmyolo_coco_sample``), so two such files never replace each other's rows.
``convert_runs`` keeps every run (``format`` is the reader); rows a run replaces are counted in its
``replaced`` column and said by ``write``.
"""

from __future__ import annotations

import csv
import importlib
import io
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import pyarrow as pa

import data_schemas as ds
from core.workspace import Workspace, now, to_json
from curate.convert.coco import normalise_category, read_file_bytes
from curate.convert.core import IGNORE, Collector, ConvertError, ConvertOptions, ConvertResult, build

Reader = Callable[..., Collector]


@dataclass(frozen=True)
class Format:
    module: str  # curate.convert.<module>
    reader: str  # function name, or "reader:<name>" for a factory taking the dataset name
    detection: bool  # emits ground + templated rec samples
    # --ann file names that are the publisher's own; None: every file is (the reader's own format).
    # Any other --ann file of this generic format is named after itself (default_name).
    own_files: str | None = None

    def load(self) -> Reader:
        # imported on use, so a dataset's reader never needs another format's dependencies
        mod = importlib.import_module(f"curate.convert.{self.module}")
        if self.reader.startswith("reader:"):
            return mod.reader(self.reader.split(":", 1)[1])
        return getattr(mod, self.reader)


FORMATS: dict[str, Format] = {
    "refcoco": Format("refer", "reader:refcoco", detection=False),
    "refcoco+": Format("refer", "reader:refcoco+", detection=False),
    "refcocog": Format("refer", "reader:refcocog", detection=False),
    "coda": Format("coco", "read_coda", detection=True, own_files=r"annotations\.json|corner_case\.json"),
    "bdd100k": Format("bdd", "read_bdd", detection=True, own_files=r"(det|bdd100k_labels_images)_\w+\.json"),
    "cctsdb": Format("cctsdb", "read_cctsdb", detection=True),
    "vlmr1-jsonl": Format("vlmr1", "read_vlmr1", detection=False),
    "lmms-parquet": Format("lmms", "read_lmms", detection=False),
}
DATASETS = tuple(FORMATS)
NAME = re.compile(r"[a-z0-9][a-z0-9_.+-]{0,63}")  # safe in ids, folder names and SQL literals


def default_name(dataset: str, ann: Path | None) -> str:
    """The name a conversion's rows land under without ``--name`` (module docstring)."""
    own = FORMATS[dataset].own_files if dataset in FORMATS else None
    if own is None or ann is None or Path(ann).is_dir() or re.fullmatch(own, Path(ann).name):
        return dataset
    stem = re.sub(r"[^a-z0-9_.+-]+", "_", Path(ann).stem.lower()).strip("._-+")
    if not stem or stem in FORMATS:  # never another format's dataset
        stem = f"{dataset}-{stem}".strip("-")
    return stem[:64]


def check_name(name: str) -> str:
    if not NAME.fullmatch(name):
        raise ConvertError(
            f"--name {name!r}: use 1-64 lower-case letters, digits and _ . + - (starting with a letter or digit)"
        )
    return name


def convert(
    dataset: str,
    root: Path | None = None,
    *,
    images: Path | None = None,
    ann: Path | None = None,
    split: str | None = None,
    split_by: str | None = None,
    options: ConvertOptions = ConvertOptions(),
    extra: dict[str, Any] | None = None,
    name: str | None = None,
) -> ConvertResult:
    """Read one dataset in its publisher's format and validate it (no workspace I/O); the rows
    land under ``name`` (default: ``dataset``)."""
    fmt = FORMATS.get(dataset)
    if fmt is None:
        raise ConvertError(f"unknown dataset '{dataset}' (choose from {', '.join(DATASETS)})")
    name = check_name(name or dataset)
    if root is None and ann is None:
        raise ConvertError(f"{dataset}: give --root DIR or --ann FILE")
    if root is not None and not Path(root).is_dir():
        raise ConvertError(f"{root}: dataset root is not a directory")
    extra = dict(extra or {})
    if extra.get("image_size") is not None:  # every reader's images, through the core
        extra["image_size"] = image_size(extra["image_size"])
        options = replace(options, image_size=extra["image_size"])
    col = fmt.load()(
        root=Path(root) if root else None,
        images=Path(images) if images else None,
        split=split,
        ann=Path(ann) if ann else None,
        split_by=split_by,
        options=options,
        **extra,
    )
    col.rename(name)
    return replace(build(col, options, detection=fmt.detection), format=dataset)


def image_size(value: Any) -> tuple[float, float]:
    """``--image-size`` as (width, height), or one line saying what is wrong with it."""
    vals = list(value) if isinstance(value, list | tuple) else []
    ok = len(vals) == 2 and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0 for v in vals
    )
    if not ok:
        raise ConvertError(f"--image-size must be two positive numbers WIDTH HEIGHT, got {value!r}")
    return float(vals[0]), float(vals[1])


def require_usable(result: ConvertResult) -> None:
    """One line naming the files when a conversion kept no record: nothing may replace earlier rows."""
    if result.usable:
        return
    parts = []
    for kind, c in result.counts.items():
        if c["in"]:
            why = ", ".join(f"{r} {n}" for r, n in result.by_reason.get(kind, {}).items())
            parts.append(f"{c['in']} {kind} record(s), all rejected ({why})")
    reasons = {r for rs in result.by_reason.values() for r in rs}
    hint = ""
    if "missing_image" in reasons:
        hint = "; give --images DIR, or --no-check-images"
    elif "missing_size" in reasons:
        hint = "; give --image-size WxH, or the images"
    what = "; ".join(parts) if parts else "no record in it"
    names = ", ".join(result.sources) or result.dataset
    raise ConvertError(f"{names}: no usable record ({what}){hint}; nothing written")


def write(ws: Workspace, result: ConvertResult, options: ConvertOptions, started_at: datetime) -> list[str]:
    """Store a conversion: the dataset's Parquet files, its DuckDB rows, and its ``convert_runs`` rows
    appended to the history (their ``options`` JSON also holds the reader's ``notes``, e.g.
    ``voc_filename_from_stem``). Returns the lines that say which earlier rows it replaced."""
    require_usable(result)
    splits = result.splits or ["all"]
    replaced = ws.replaced_rows(result.dataset, splits)
    earlier = _current_runs(ws.read_table(result.dataset, "convert_runs"), splits) if replaced else []
    finished = now()
    recorded = json.loads((result.options or options).as_json())
    if result.notes:
        recorded["notes"] = result.notes
    runs = []
    for kind, c in result.counts.items():
        runs.append(
            dict(
                dataset=result.dataset,
                split="+".join(splits),  # counts cover the whole conversion
                source=",".join(result.sources),
                started_at=started_at,
                finished_at=finished,
                kind=kind,
                n_in=c["in"],
                n_out=c["out"],
                n_rejected=c["rejected"],
                rejected_by_reason=to_json(result.by_reason.get(kind, {})),
                options=json.dumps(recorded, sort_keys=True),
                format=result.format or result.dataset,
                replaced=to_json({**replaced, "runs": [r["started_at"] for r in earlier]})
                if replaced
                else None,
            )
        )
    ws.replace_dataset(
        result.dataset,
        splits,
        {
            "images": result.images,
            "objects": result.objects,
            "samples": result.samples,
            "rejects": result.rejects,
            "convert_runs": pa.Table.from_pylist(runs, schema=ds.CONVERT_RUNS),
        },
    )
    return [_replaced_line(result, splits, replaced, earlier)] if replaced else []


def _current_runs(history: pa.Table | None, splits: list[str]) -> list[dict]:
    """The runs whose rows of ``splits`` are in the tables now: per split, the latest run holding it."""
    if history is None:
        return []
    runs = {
        r["started_at"]: r for r in history.select(["started_at", "split", "source", "format"]).to_pylist()
    }
    current = {}
    for split in splits:
        holding = [r for r in runs.values() if split in r["split"].split("+")]
        if holding:
            latest = max(holding, key=lambda r: r["started_at"])
            current[latest["started_at"]] = latest
    return sorted(current.values(), key=lambda r: r["started_at"])


def _replaced_line(
    result: ConvertResult, splits: list[str], replaced: dict[str, int], earlier: list[dict]
) -> str:
    what = ", ".join(
        f"{replaced[t]:,} {t}" for t in ("samples", "images", "objects", "rejects") if t in replaced
    )
    where = f"{result.dataset}/{'+'.join(splits)}"
    source = ",".join(result.sources)
    same = bool(earlier) and all(
        r["source"] == source and r["format"] in (None, result.format) for r in earlier
    )
    runs = "; ".join(
        f"`convert {r['format'] or result.dataset}` of {_short(r['source'])} ({r['split']}) "
        f"at {r['started_at']:%Y-%m-%d %H:%M:%S}"
        for r in earlier
    )
    if same:
        return f"re-run: replaced its own earlier rows of {where} ({what}; from {runs})"
    by = f" written by {runs}" if runs else ""
    return f"replaced rows of {where}: {what}{by}; give --name NAME to keep two conversions apart"


def _short(sources: str) -> str:
    names = sources.split(",")
    return names[0] if len(names) == 1 else f"{names[0]} and {len(names) - 1} more files"


def load_category_map(path: Path) -> dict[str, str]:
    """``--category-map FILE``: a JSON object ``{"source name": "category" | "ignore"}`` or a CSV of
    ``source,category`` lines (an optional header, ``#`` comments); names are matched as the
    readers normalise them (lower case, single spaces). One line names the file and the bad record."""
    path = Path(path)
    data = read_file_bytes(path, "a JSON or CSV category map")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConvertError(f"{path}: not UTF-8 text (expected a JSON or CSV category map)") from None
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            obj = json.loads(text)
        except ValueError as e:
            raise ConvertError(f"{path}: not valid json: {e}") from None
        if not isinstance(obj, dict):
            raise ConvertError(
                f'{path}: expected a json object {{"source name": "category"}}, got {type(obj).__name__}'
            )
        pairs = [(f"key {k!r}", k, v) for k, v in obj.items()]
    else:
        rows = [
            (n, r) for n, r in enumerate(csv.reader(io.StringIO(text)), 1) if r and not r[0].startswith("#")
        ]
        if rows and [c.strip().lower() for c in rows[0][1][:2]] in (
            ["source", "category"],
            ["name", "category"],
        ):
            rows = rows[1:]  # the header
        for n, r in rows:
            if len([c for c in r if c.strip()]) != 2 or len(r) > 2:
                raise ConvertError(f"{path}: line {n}: expected 'source,category', got {','.join(r)!r}")
        pairs = [(f"line {n}", r[0], r[1]) for n, r in rows]
    out: dict[str, str] = {}
    for where, key, value in pairs:
        src = normalise_category(key)
        dst = (
            IGNORE
            if isinstance(value, str) and value.strip().lower() == IGNORE
            else normalise_category(value)
        )
        if src is None or dst is None:
            want, got = ("a source name", key) if src is None else ('a category name or "ignore"', value)
            raise ConvertError(f"{path}: {where}: expected {want}, got {got!r}")
        if out.get(src, dst) != dst:
            raise ConvertError(f"{path}: {where}: {src!r} is mapped twice ({out[src]!r} and {dst!r})")
        out[src] = dst
    if not out:
        raise ConvertError(f"{path}: no mapping in it (expected source,category lines or a json object)")
    return out


def empty_hint(result: ConvertResult) -> str | None:
    """One line for a conversion that kept no sample: why, and what to do."""
    if result.samples.num_rows:
        return None
    objects = result.counts.get("object", {})
    if result.unknown_categories:
        names = ", ".join(list(result.unknown_categories)[:8])
        return (
            f"no samples: {sum(result.unknown_categories.values())} box(es) of categories {result.format or result.dataset} "
            f'does not know ({names}); map them with --category-map FILE (JSON {{"dog": "animal"}} or CSV '
            'lines source,category; "ignore" drops a class)'
        )
    if not objects.get("in") and not result.counts.get("expression", {}).get("in"):
        return "no samples: the labels hold no box"
    why = (
        ", ".join(f"{r} {n}" for rs in result.by_reason.values() for r, n in rs.items())
        or "every box is ignored or crowd"
    )
    return f"no samples: no box or expression became a target ({why}); see the rejects table"


__all__ = [
    "DATASETS",
    "ConvertError",
    "ConvertOptions",
    "ConvertResult",
    "convert",
    "default_name",
    "empty_hint",
    "image_size",
    "load_category_map",
    "require_usable",
    "write",
]
