"""The reproduction benchmark: synthetic driving data with known difficulty and known label noise.

``write_benchmark(out)`` renders, with the scene generator of ``pipelines.synth``, a grounding
stage and a driving stage in the publishers' own formats, each with train / val / test splits:

    refer/refcoco{,+,g}    refer layout (instances.json + refs(unc|umd).p) over coco/train2014:
                           train / val / testA / testB (refcocog: train / val / test)
    coda/{train,val,test}  CODA's COCO-style annotations.json + images/ (the real CODA is val-only)
    bdd100k                det_20 ``det_train.json`` and ``det_test.json``, 2018-format val

Label noise: ``noise`` (default 10%) of the boxes of every *train* split are shifted, rescaled or
relabelled (``pipelines.synth.corrupt``); val and test are clean. ``latent.parquet`` records, for
every written object, the truth the generator drew: the true box, size, occlusion, truncation,
night / fog / rain, clutter, the expressions and their complexity, and whether (and how) the
annotation was corrupted.

``sample_truth(ws, latent)`` joins the converted samples back to those objects and gives every
sample its latent difficulty (below) and a ``corrupted`` flag: one of its target boxes carries
injected noise, or (``lost``) it is a ``ground`` sample one of whose targets was relabelled into
another category's sample. Latent difficulty is a definition, made before looking at any score:
within each (dataset, split) pool each factor becomes a percentile rank in [0, 1] (ties
averaged), and

    latent = mean(r(-size), r(occlusion), r(truncation), r(weather), r(clutter), r(expression))

with, per sample, size = the smallest target's box area / image area, occlusion and truncation the
largest of its targets', weather = night + fog density + 0.5 rain, clutter = objects in the
frame, expression = the annotated expression's complexity (refer: the generator's count of
attributes and relations it used; templated CODA / BDD expressions: their spatial and attribute
words; ``ground`` prompts, a bare category: 0). ``bucket`` cuts it into tertiles per pool:
easy / medium / hard. ``latent_unread`` is the same mean over truncation, weather and clutter only,
the factors the heuristic scorer does not read (it reads size, occlusion and the expression).

Sizes: ``FULL`` (about 5,000 samples after conversion) and ``QUICK`` (a few hundred).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import polars as pl

from core.errors import CurateError
from core.workspace import Workspace
from pipelines.synth import bdd, coda, common, materialise, refer

BENCH_VERSION = 1
FULL = {
    "refer": 100,
    "coda_train": 150,
    "coda_val": 25,
    "coda_test": 40,
    "bdd_train": 150,
    "bdd_val": 25,
    "bdd_test": 40,
}
QUICK = {
    "refer": 4,
    "coda_train": 6,
    "coda_val": 4,
    "coda_test": 4,
    "bdd_train": 6,
    "bdd_val": 4,
    "bdd_test": 4,
}
FACTORS = ("size", "occlusion", "truncation", "weather", "clutter", "expression")
# the factors the heuristic scorer (curate/tier.py: size, occlusion, expression) does not read: a
# ground truth that does not favour it
UNREAD = ("truncation", "weather", "clutter")
NOISE_KINDS = ("shift", "rescale", "swap")
LOST = "lost"  # a ground sample whose target was relabelled away (swap) into another category's sample
BUCKETS = ("easy", "medium", "hard")


TRAIN_SIZES = ("coda_train", "bdd_train")  # the driving train splits' image counts


def with_train_multiple(sizes: dict[str, int], multiple: float) -> dict[str, int]:
    """``sizes`` with ``multiple`` times the driving train images (rounded), every other split as it
    is: each split draws from its own seed stream, so its samples stay the same ones (the scenes of
    the smaller train split too; which train labels the noise corrupts is drawn again)."""
    return dict(sizes) | {k: round(sizes[k] * multiple) for k in TRAIN_SIZES}


class BenchmarkError(CurateError):
    """A benchmark that cannot be written or joined back to its samples (one line)."""


def bench_params(seed: int = 1, noise: float = 0.10, sizes: dict[str, int] | None = None) -> dict[str, Any]:
    sizes = dict(FULL if sizes is None else sizes)
    unknown = sorted(set(sizes) - set(FULL))
    if unknown:
        raise BenchmarkError(f"unknown size(s) {', '.join(unknown)} (known: {', '.join(FULL)})")
    if any(int(v) < 1 for v in sizes.values()) or sizes.get("bdd_train", 5) < 5:
        raise BenchmarkError("every size must be >= 1 (bdd_train >= 5: its traps need a few frames)")
    if not 0.0 <= noise <= 1.0:
        raise BenchmarkError(f"noise must lie in [0, 1], got {noise!r}")
    return {"benchmark": BENCH_VERSION, "seed": int(seed), "noise": float(noise), "sizes": sizes}


def _generate(root: Path, p: dict[str, Any]) -> None:
    seed, noise, sz = p["seed"], p["noise"], p["sizes"]
    rows = refer.build_refer(root, seed, sz["refer"], noise)
    codes = {"train": common.BENCH_CODES["coda_train"], "val": common.CODES["coda"]}
    codes["test"] = common.BENCH_CODES["coda_test"]
    for split, code in codes.items():
        n = sz[f"coda_{split}"]
        rows += coda.build_coda(
            root, seed, n, split=split, code=code, noise=noise if split == "train" else 0.0
        )
    rows += bdd.build_bdd(root, seed, sz["bdd_train"], sz["bdd_val"], noise, n_test=sz["bdd_test"])
    common.write_latent(root / "latent.parquet", rows)


def entries(out: Path) -> dict[str, dict[str, Any]]:
    """{name: keyword arguments of ``curate.convert.convert``} for a benchmark folder."""
    out = Path(out)
    coco, bdd = out / "coco" / "train2014", out / "bdd100k"
    e: dict[str, dict[str, Any]] = {
        name: {"dataset": name, "root": out / "refer" / name, "images": coco, "split_by": by}
        for name, by in (("refcoco", "unc"), ("refcoco+", "unc"), ("refcocog", "umd"))
    }
    for split in ("train", "val", "test"):
        e[f"coda-{split}"] = {"dataset": "coda", "root": out / "coda" / split, "split": split}
    for split, ann in (
        ("train", "det_20/det_train.json"),
        ("val", "bdd100k_labels_images_val.json"),
        ("test", "det_20/det_test.json"),
    ):
        e[f"bdd100k-{split}"] = {
            "dataset": "bdd100k",
            "ann": bdd / "labels" / ann,
            "images": bdd / "images" / "100k" / split,
            "split": split,
        }
    return e


# ----------------------------------------------------------------------------------------------
# the grounding-only corpus of the ``base-refer`` model (docs/base-model.md, "The base-refer model")

REFER_CORPUS_VERSION = 1
# what a RefCOCO-pretrained model has seen: COCO photographs' referring expressions and COCO's
# detection classes on the same images; what it has not: road-camera frames (CODA / BDD100K
# layouts), their corner-case classes and vocabulary, and fog
REFER_CORPUS_CONDITIONS = {"p_fog": 0.0}
# the class names its prompts use (COCO's, pipelines.synth.refer.COCO_CATS as drawn)
REFER_CORPUS_CATEGORIES = frozenset(
    name for cid, name, _ in refer.COCO_CATS if cid in set(refer.COCO_OF_KIND.values())
)
# what the corpus held out, as predicates over a sample's class name and its latent fog: the
# competence table's held-out rows and the reproduction's gains per held-out factor
HELD_OUT: dict[str, Callable[[str, float], bool]] = {
    "fog": lambda category, fog: fog > 0,
    "class name outside COCO's": lambda category, fog: category not in REFER_CORPUS_CATEGORIES,
}


def write_refer_corpus(out: Path, seed: int, n_images: int) -> dict[str, dict[str, Any]]:
    """One world of the ``base-refer`` corpus under ``out`` (atomic, like ``write_benchmark``):
    RefCOCO / RefCOCO+ / RefCOCOg over ``n_images`` COCO-style frames without fog, clean labels,
    and the same frames' ``instances.json`` read as COCO detection (``ground`` prompts of COCO's
    own class names: ``person``, not the driving sets' ``pedestrian``). Returns its entries."""
    out = Path(out)
    p = {"refer_corpus": REFER_CORPUS_VERSION, "seed": int(seed), "n_images": int(n_images)}

    def generate(root: Path, q: dict[str, Any]) -> None:
        rows = refer.build_refer(root, q["seed"], q["n_images"], 0.0, conditions=REFER_CORPUS_CONDITIONS)
        common.write_latent(root / "latent.parquet", rows)

    materialise(out, p, generate)
    e = {k: v for k, v in entries(out).items() if k in ("refcoco", "refcoco+", "refcocog")}
    e["coco-detection"] = {
        "dataset": "coda",
        "ann": out / "refer" / "refcoco" / "instances.json",
        "images": out / "coco" / "train2014",
        "split": "all",
    }
    return e


def write_benchmark(
    out: Path, seed: int = 1, *, noise: float = 0.10, sizes: dict[str, int] | None = None
) -> dict[str, dict[str, Any]]:
    """Write the benchmark under ``out`` (atomic; a rerun with the same parameters does nothing)."""
    out = Path(out)
    materialise(out, bench_params(seed, noise, sizes), _generate)
    return entries(out)


# ----------------------------------------------------------------------------------------------
# samples -> the truth behind them


def _pct_rank(col: str) -> pl.Expr:
    n = pl.len().over("dataset", "split")
    r = (pl.col(col).rank("average").over("dataset", "split") - 1) / (n - 1)
    return pl.when(n > 1).then(r).otherwise(0.5)


def _frame(con, sql: str) -> pl.DataFrame:
    return pl.from_arrow(con.sql(sql).to_arrow_table())


def sample_truth(ws: Workspace, latent_path: Path) -> pl.DataFrame:
    """One row per converted sample: its latent factors, ``latent`` difficulty, ``bucket`` and
    ``latent_unread`` (the mean rank of the ``UNREAD`` factors), ``corrupted`` / ``noise`` (the
    injected noise kinds of its targets, and ``lost`` for a target relabelled away). Every sample must find
    every one of its target objects in ``latent_path``; one that does not is an error."""
    latent = pl.read_parquet(latent_path).select(
        "dataset", "split", "file_name", "source_id", "corrupted", "noise", "size", "occlusion", "truncation",
        "night", "fog", "rain", "clutter", "expressions", "expr_complexity", "orig_category",
    )  # fmt: skip
    # BDD100K labels are identified by frame name and position (the converter's object id); the
    # latent rows of a frame are in label order
    pos = pl.int_range(pl.len()).over("dataset", "split", "file_name").cast(pl.String)
    latent = latent.with_columns(
        source_id=pl.when(pl.col("dataset") == "bdd100k")
        .then(pl.col("file_name") + ":" + pos)
        .otherwise(pl.col("source_id"))
    )
    with ws.connect(read_only=True) as con:
        samples = _frame(
            con,
            "SELECT s.sample_id, s.dataset, s.split, s.task, s.category, s.prompt_text, s.expr_source, "
            "s.expr_spatial, s.expr_attr, s.object_ids, i.file_name AS image_file "
            "FROM samples s JOIN images i USING (image_id)",
        )
        objects = _frame(
            con,
            "SELECT o.object_id, o.dataset, o.split, i.file_name, o.source_id FROM objects o JOIN images i USING (image_id)",
        )
    targets = (
        samples.select("sample_id", "object_ids")
        .explode("object_ids")
        .rename({"object_ids": "object_id"})
        .join(objects, on="object_id", how="left")
        .join(latent, on=["dataset", "split", "file_name", "source_id"], how="left")
    )
    lost = targets.filter(pl.col("size").is_null())
    if lost.height:
        r = lost.row(0, named=True)
        raise BenchmarkError(
            f"{latent_path}: {lost.height} sample target(s) have no latent record "
            f"(first: sample {r['sample_id']}, object {r['object_id']})"
        )
    # the annotated expression's complexity, where the generator wrote expressions (refer)
    expr = (
        targets.select("sample_id", "expressions", "expr_complexity")
        .explode("expressions", "expr_complexity")
        .join(samples.select("sample_id", "prompt_text"), on="sample_id")
        .filter(pl.col("expressions") == pl.col("prompt_text"))
        .group_by("sample_id")
        .agg(pl.col("expr_complexity").max().alias("latent_expr"))
    )
    per = targets.group_by("sample_id").agg(
        pl.col("size").min(),
        pl.col("occlusion").max(),
        pl.col("truncation").max(),
        (pl.col("night").cast(pl.Float64) + pl.col("fog") + 0.5 * pl.col("rain").cast(pl.Float64))
        .max()
        .alias("weather"),
        pl.col("clutter").max(),
        pl.col("fog").max(),
        pl.col("corrupted").any(),
        pl.col("noise").drop_nulls().unique().sort().str.join(",").alias("noise"),
    )
    per = _with_lost_targets(per, latent, samples)
    df = (
        samples.drop("object_ids", "image_file", "category")
        .join(per, on="sample_id")
        .join(expr, on="sample_id", how="left")
        .with_columns(
            expression=pl.when(pl.col("task") == "ground")
            .then(0)
            .when(pl.col("expr_source") == "human")
            .then(pl.col("latent_expr").fill_null(pl.col("expr_spatial") + pl.col("expr_attr")))
            .otherwise(pl.col("expr_spatial") + pl.col("expr_attr"))
            .cast(pl.Float64),
            noise=pl.when(pl.col("noise") == "").then(None).otherwise(pl.col("noise")),
        )
        .with_columns(neg_size=-pl.col("size"))
    )
    return _latent_ranks(df).drop("neg_size", "latent_expr").sort("sample_id")


def _with_lost_targets(per: pl.DataFrame, latent: pl.DataFrame, samples: pl.DataFrame) -> pl.DataFrame:
    """``per`` with the ground samples that lost a target marked corrupted (noise kind ``lost``)."""
    # a relabelled (swapped) box also corrupts the ground sample of the category it left: that
    # sample lost a target (its own targets are clean, so only this join can see it)
    left = (
        latent.filter(pl.col("noise") == "swap")
        .select(
            "dataset",
            "split",
            pl.col("file_name").alias("image_file"),
            pl.col("orig_category").alias("category"),
        )
        .unique()
        .with_columns(lost_target=pl.lit(True))
    )
    lost_ids = (
        samples.filter(pl.col("task") == "ground")
        .join(left, on=["dataset", "split", "image_file", "category"], how="inner")
        .select("sample_id", "lost_target")
    )
    return (
        per.join(lost_ids, on="sample_id", how="left")
        .with_columns(pl.col("lost_target").fill_null(False))
        .with_columns(
            corrupted=pl.col("corrupted") | pl.col("lost_target"),
            noise=pl.concat_str(
                [pl.col("noise"), pl.when(pl.col("lost_target")).then(pl.lit(LOST)).otherwise(pl.lit(""))],
                separator=",",
                ignore_nulls=True,
            ).str.strip_chars(","),
        )
    )


def _latent_ranks(df: pl.DataFrame) -> pl.DataFrame:
    """Each factor's percentile rank, their means (``latent``, ``latent_unread``) and the tertile
    ``bucket`` of ``latent`` within each dataset split."""
    ranks = [_pct_rank("neg_size" if f == "size" else f).alias(f"r_{f}") for f in FACTORS]
    # joins and SQL leave rows in no fixed order: sort first, so that tied latent values fall into
    # buckets by sample id and the same data always gives the same buckets
    df = (
        df.sort("sample_id")
        .with_columns(ranks)
        .with_columns(
            latent=pl.mean_horizontal([f"r_{f}" for f in FACTORS]),
            latent_unread=pl.mean_horizontal([f"r_{f}" for f in UNREAD]),
        )
    )
    n = pl.len().over("dataset", "split")
    q = (pl.col("latent").rank("ordinal").over("dataset", "split") - 1) * 3 // n
    df = df.with_columns(
        bucket=pl.when(q == 0)
        .then(pl.lit(BUCKETS[0]))
        .when(q == 1)
        .then(pl.lit(BUCKETS[1]))
        .otherwise(pl.lit(BUCKETS[2]))
    )
    return df


__all__ = [
    "BUCKETS",
    "FACTORS",
    "FULL",
    "LOST",
    "NOISE_KINDS",
    "QUICK",
    "UNREAD",
    "BenchmarkError",
    "bench_params",
    "entries",
    "sample_truth",
    "write_benchmark",
]
