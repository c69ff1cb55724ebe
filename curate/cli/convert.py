"""`curate convert`: one dataset's annotation files to validated Parquet and DuckDB tables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from core.cli_options import (
    WorkspaceOpt,
    console,
    fail,
    os_error,
)
from core.errors import CurateError
from core.workspace import Workspace, now
from curate import convert as conversion


def convert(
    dataset: Annotated[
        str,
        typer.Argument(help="refcoco, refcoco+, refcocog, coda, bdd100k, cctsdb, vlmr1-jsonl, lmms-parquet"),
    ],
    root: Annotated[
        Path | None, typer.Option(help="Dataset root folder (layout per dataset: see docs/curation.md).")
    ] = None,
    ann: Annotated[
        Path | None,
        typer.Option(
            help="One annotation file (or folder) instead of a root: a COCO/CODA json, a BDD100K/Scalabel json "
            "or folder of per-video jsons, a CCTSDB TXT or VOC XML folder, VLM-R1 'a.jsonl:b.json', a parquet."
        ),
    ] = None,
    images: Annotated[Path | None, typer.Option(help="Image folder, if not the dataset's default.")] = None,
    split_by: Annotated[
        str | None, typer.Option("--split-by", help="refer split: unc, umd or google.")
    ] = None,
    split: Annotated[
        str | None, typer.Option(help="Split to convert (refer) or that the file holds.")
    ] = None,
    label_format: Annotated[
        str | None,
        typer.Option("--format", help="bdd100k --root: which labels to read: det_20, 2018 or box_track_20."),
    ] = None,
    check_images: Annotated[
        bool, typer.Option(help="Stat every image file; missing ones are rejected.")
    ] = True,
    image_size: Annotated[
        str | None,
        typer.Option(
            help="WxH for every image whose labels lack a size (BDD100K: 1280x720, CCTSDB TXT, ...)."
        ),
    ] = None,
    min_overlap: Annotated[
        float, typer.Option(help="Keep (clipped) a box crossing the border if this share lies inside.")
    ] = 0.5,
    min_side: Annotated[
        float, typer.Option(help="Reject boxes narrower or shorter than this (pixels, after clipping).")
    ] = 1.0,
    templated: Annotated[
        bool, typer.Option(help="Detection datasets: also emit templated rec samples.")
    ] = True,
    name: Annotated[
        str | None,
        typer.Option(
            help="Dataset name the rows land under (default: DATASET; a foreign COCO/Scalabel --ann file: its name)."
        ),
    ] = None,
    category_map: Annotated[
        Path | None,
        typer.Option(
            help="A JSON object or CSV of source,category: renames classes; the category ignore drops one."
        ),
    ] = None,
    workspace: WorkspaceOpt = Path("workspace"),
):
    """Convert one dataset's annotation files to validated Parquet + DuckDB tables."""
    named = name is not None
    name = name or conversion.default_name(dataset, ann)
    opts = _options(
        category_map,
        min_overlap=min_overlap,
        min_side=min_side,
        check_images=check_images,
        templated=templated,
    )
    extra = _extra(dataset, name, workspace, label_format, image_size)
    started = now()
    try:
        with console.status(f"converting {dataset} ..."):
            result = conversion.convert(
                dataset,
                root,
                images=images,
                ann=ann,
                split=split,
                split_by=split_by,
                options=opts,
                extra=extra,
                name=name,
            )
            if not named and name != dataset:
                console.print(
                    f"dataset name: {name}, the file's own (--name NAME picks another)", highlight=False
                )
            for line in result.messages:
                console.print(line, highlight=False, soft_wrap=True)
            replaced = conversion.write(Workspace(workspace), result, opts, started)
    except CurateError as e:
        fail(str(e))
    except OSError as e:
        fail(os_error(e))
    print_counts(result)
    for line in replaced:
        console.print(line, highlight=False, soft_wrap=True)


def _options(category_map: Path | None, **kw) -> conversion.ConvertOptions:
    """The options every converter takes; a bad --category-map fails in one line."""
    try:
        cmap = conversion.load_category_map(category_map) if category_map is not None else None
    except CurateError as e:
        fail(str(e))
    return conversion.ConvertOptions(**kw, category_map=cmap)


def _extra(
    dataset: str, name: str, workspace: Path, label_format: str | None, image_size: str | None
) -> dict:
    """What some converters take beyond the options: where fetched images go, BDD100K's label
    release, the size of images whose labels lack one (a bad flag fails in one line)."""
    extra: dict = {"workspace_images": Workspace(workspace).root / "images" / name}
    if label_format is not None:
        if dataset != "bdd100k":
            fail(f"--format picks BDD100K's label release; {dataset} has one format")
        extra["label_format"] = label_format
    if image_size:
        try:
            w, h = (float(v) for v in image_size.lower().split("x"))
        except ValueError:
            fail(f"--image-size {image_size!r}: expected WxH, e.g. 1280x720")
        extra["image_size"] = (w, h)
    return extra


def print_counts(result) -> None:
    t = Table(title=f"{result.dataset}: records in = out + rejected", title_justify="left")
    for c in ("kind", "in", "out", "rejected"):
        t.add_column(c, justify="right" if c != "kind" else "left")
    for kind, c in result.counts.items():
        t.add_row(kind, str(c["in"]), str(c["out"]), str(c["rejected"]))
    console.print(t)
    reasons = [(k, r, n) for k, rs in result.by_reason.items() for r, n in rs.items()]
    if reasons:
        rt = Table(title="rejected by reason", title_justify="left")
        for c in ("kind", "reason", "count"):
            rt.add_column(c, justify="right" if c == "count" else "left")
        for k, r, n in reasons:
            rt.add_row(k, r, str(n))
        console.print(rt)
    for note, n in result.notes.items():
        console.print(f"note: {note}: {n}")
    if result.unknown_categories:
        names = ", ".join(f"{c} ({n})" for c, n in result.unknown_categories.items())
        console.print(f"unknown categories (rejected): {names}", highlight=False, soft_wrap=True)
    by_task: dict[str, int] = {}
    for task in result.samples.column("task").to_pylist():
        by_task[task] = by_task.get(task, 0) + 1
    console.print(
        f"samples: {result.samples.num_rows} ({', '.join(f'{k} {v}' for k, v in sorted(by_task.items()))}) "
        f"over splits {', '.join(result.splits)}"
    )
    hint = conversion.empty_hint(result)
    if hint:
        console.print(hint, highlight=False, soft_wrap=True)
