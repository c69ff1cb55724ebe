"""Samples and their heuristic difficulty features, built from validated objects and expressions.

Sample kinds:
- ``rec`` from a human expression (RefCOCO family, VLM-R1, lmms-lab): one expression -> one box.
- ``ground`` (detection datasets): one category of one image -> every box of it (crowd and
  ``ignored`` boxes are never targets).
- ``rec`` from a template (detection datasets), only where the template is unambiguous:
  the only instance of its category ("the occluded pedestrian"), the instance clearly furthest left
  or right (its centre at least 10% of the image width from the next one: "the car on the far
  left"), or the clearly largest (at least twice the area of the next: "the largest truck").

Heuristic features (the paper's ablation scorer): number of targets, relative size (mean and min
of box area / image area), share of targets occluded / truncated (null when the source does not
say), expression complexity (word tokens, spatial words, attribute words) and condition.
``condition`` is one label, by priority: fog, night, rain, snow, dusk, day, unknown.
"""

from __future__ import annotations

import polars as pl

from core.vocabulary import ATTRIBUTE_WORDS, SPATIAL_WORDS
from data_schemas import SAMPLES

GAP = 0.10  # min centre gap (share of image width) for "far left"/"far right"
LARGEST_RATIO = 2.0  # min area ratio to the runner-up for "largest"


def display_name(category: pl.Expr) -> pl.Expr:
    return category.str.replace_all("_", " ")


def condition_expr(weather: pl.Expr, timeofday: pl.Expr) -> pl.Expr:
    w = weather.fill_null("").str.to_lowercase()
    t = timeofday.fill_null("").str.to_lowercase()
    known_weather = w.is_in(["sunny", "clear", "cloudy", "overcast", "partly cloudy"])
    return (
        pl.when(w.str.contains("fog"))
        .then(pl.lit("fog"))
        .when(t == "night")
        .then(pl.lit("night"))
        .when(w.str.contains("rain"))
        .then(pl.lit("rain"))
        .when(w.str.contains("snow"))
        .then(pl.lit("snow"))
        .when(t.str.contains("dawn") | t.str.contains("dusk"))
        .then(pl.lit("dusk"))
        .when(t.is_in(["day", "daytime"]) | known_weather)
        .then(pl.lit("day"))
        .otherwise(pl.lit("unknown"))
    )


def _word_count(words: list[str]) -> pl.Expr:
    # one regex pass per row: far cheaper than splitting into lists and testing membership
    return (
        pl.col("prompt_text")
        .str.to_lowercase()
        .str.count_matches(r"\b(?:" + "|".join(words) + r")\b")
        .cast(pl.Int32)
    )


def with_features(samples: pl.DataFrame) -> pl.DataFrame:
    """Adds the heuristic difficulty columns. Needs boxes, area_mean, area_min, occ, trunc (shares),
    width, height, prompt_text, weather, timeofday."""
    img_area = pl.col("width").cast(pl.Float64) * pl.col("height").cast(pl.Float64)
    return samples.with_columns(
        pl.col("boxes").list.len().cast(pl.Int32).alias("n_targets"),
        (pl.col("area_mean") / img_area).alias("rel_size"),
        (pl.col("area_min") / img_area).alias("min_rel_size"),
        pl.col("occ").alias("occlusion"),
        pl.col("trunc").alias("truncation"),
        pl.col("prompt_text").str.count_matches(r"\w+").cast(pl.Int32).alias("expr_tokens"),
        _word_count(SPATIAL_WORDS).alias("expr_spatial"),
        _word_count(ATTRIBUTE_WORDS).alias("expr_attr"),
        condition_expr(pl.col("weather"), pl.col("timeofday")).alias("condition"),
    )


def sample_ids(df: pl.DataFrame, dataset: str, extra: str) -> pl.Series:
    """``<dataset>:<16 hex of sha1(dataset, image, task, sorted object ids, extra)>``.

    The key is built by polars and hashed by DuckDB's sha1 (both vectorised): a per-row Python
    hash costs seconds on a BDD100K-scale file. Same ids as ``core.stable_id`` over the same parts.
    """
    import duckdb

    key = pl.concat_str(
        [
            pl.lit(dataset),
            pl.col("image_id"),
            pl.col("task"),
            pl.col("object_ids").list.join(","),  # source order: deterministic for a given file
            pl.col(extra).cast(pl.String).fill_null("None"),
        ],
        separator="\x1f",
    )
    keys = df.select(key.alias("k"))  # noqa: F841 (scanned by DuckDB below)
    ids = duckdb.sql(f"SELECT '{dataset}:' || sha1(k)[1:16] AS sample_id FROM keys").pl()
    return ids.to_series().rename("sample_id")


def _finish(df: pl.DataFrame, dataset: str, extra: str) -> pl.DataFrame:
    return with_features(df.with_columns(sample_ids(df, dataset, extra)))


def _share(col: str) -> pl.Expr:
    # share of True among non-null values; null when every value is null
    return pl.col(col).cast(pl.Float64).mean()


def build_samples(
    dataset: str, objects: pl.DataFrame, exprs: pl.DataFrame, detection: bool, templated: bool = True
) -> pl.DataFrame:
    """All samples of a conversion. ``objects`` carry width/height/weather/timeofday of their image;
    ``exprs`` hold human expressions (source_id, object_source_id, text, expr_split). ``detection``:
    one ``ground`` sample per (image, category), and with ``templated`` the templated ``rec``."""
    parts: list[pl.DataFrame] = []
    common = ["image_id", "category", "width", "height", "weather", "timeofday"]

    def single(df: pl.DataFrame, split: pl.Expr, text: pl.Expr, source: str, key: pl.Expr) -> pl.DataFrame:
        # one-target samples: rec from an expression or a template
        return df.select(
            pl.lit(dataset).alias("dataset"),
            split.alias("split"),
            *common,
            pl.lit("rec").alias("task"),
            text.alias("prompt_text"),
            pl.concat_list("bbox").alias("boxes"),
            pl.concat_list("object_id").alias("object_ids"),
            pl.lit(source).alias("expr_source"),
            pl.col("area").alias("area_mean"),
            pl.col("area").alias("area_min"),
            pl.col("occluded").cast(pl.Float64).alias("occ"),
            pl.col("truncated").cast(pl.Float64).alias("trunc"),
            key.alias("_key"),
        )

    if exprs.height:
        rec = exprs.join(objects, on="object_source_id", how="inner", maintain_order="left")
        rec = single(
            rec,
            pl.coalesce("expr_split", "split"),
            pl.col("text").str.strip_chars(),
            "human",
            pl.col("source_id"),
        )
        parts.append(_finish(rec, dataset, "_key"))

    if detection:
        eligible = objects.filter(~pl.col("ignored") & ~pl.col("iscrowd"))
        ground = (
            eligible.group_by(["image_id", "category"], maintain_order=True)
            .agg(
                pl.col("split").first(),
                pl.col("width", "height", "weather", "timeofday").first(),
                pl.col("bbox").alias("boxes"),
                pl.col("object_id").alias("object_ids"),
                pl.col("area").mean().alias("area_mean"),
                pl.col("area").min().alias("area_min"),
                _share("occluded").alias("occ"),
                _share("truncated").alias("trunc"),
            )
            .select(
                pl.lit(dataset).alias("dataset"),
                "split",
                *common,
                pl.lit("ground").alias("task"),
                display_name(pl.col("category")).alias("prompt_text"),
                "boxes",
                "object_ids",
                pl.lit("template").alias("expr_source"),
                "area_mean",
                "area_min",
                "occ",
                "trunc",
                pl.lit("").alias("_key"),
            )
        )
        parts.append(_finish(ground, dataset, "_key"))
    if detection and templated:
        rows = _templated_rec(eligible)
        parts.append(
            _finish(
                single(rows, pl.col("split"), pl.col("prompt_text"), "template", pl.col("prompt_text")),
                dataset,
                "_key",
            )
        )

    if not parts:
        return pl.from_arrow(SAMPLES.empty_table())
    drop = ("area_mean", "area_min", "occ", "trunc", "_key", "width", "height")
    return pl.concat([p.drop(*drop) for p in parts], how="vertical")


def _templated_rec(eligible: pl.DataFrame) -> pl.DataFrame:
    """Objects an unambiguous template describes, with the template in ``prompt_text``.

    Neighbours within an (image, category) group are found by sorting once by centre x (and once by
    area) and comparing each row with the next/previous one: no per-group window functions.
    """
    b = pl.col("bbox")
    # sort only a narrow frame of integer keys; the wide rows are never moved
    keys = eligible.select(
        pl.int_range(pl.len()).alias("_i"),
        pl.col("image_id").cast(pl.Categorical).to_physical().alias("_g1"),
        pl.col("category").cast(pl.Categorical).to_physical().alias("_g2"),
        ((b.arr.get(0) + b.arr.get(2)) / 2).alias("_cx"),
        pl.col("area"),
    )
    g = ("_g1", "_g2")

    def same(offset: int) -> pl.Expr:
        return (
            (pl.col("_g1") == pl.col("_g1").shift(offset)) & (pl.col("_g2") == pl.col("_g2").shift(offset))
        ).fill_null(False)

    by_x = (
        keys.sort([*g, "_cx"])
        .select(
            "_i",
            same(1).alias("_has_prev"),
            same(-1).alias("_has_next"),
            (pl.col("_cx").shift(-1) - pl.col("_cx")).alias("_gap_next"),
            (pl.col("_cx") - pl.col("_cx").shift(1)).alias("_gap_prev"),
        )
        .sort("_i")
    )
    by_area = (
        keys.sort([*g, "area"], descending=[False, False, True])
        .select(
            "_i",
            (~same(1) & same(-1) & (pl.col("area") >= LARGEST_RATIO * pl.col("area").shift(-1))).alias(
                "_is_largest"
            ),
        )
        .sort("_i")
    )
    df = pl.concat([eligible, by_x.drop("_i"), by_area.drop("_i")], how="horizontal")
    gap = GAP * pl.col("width").cast(pl.Float64)
    attr = (
        pl.when(pl.col("occluded").fill_null(False))
        .then(pl.lit("occluded "))
        .when(pl.col("truncated").fill_null(False))
        .then(pl.lit("truncated "))
        .otherwise(pl.lit(""))
    )
    name = display_name(pl.col("category"))
    alone = ~pl.col("_has_prev") & ~pl.col("_has_next")
    text = (
        pl.when(alone)
        .then(pl.lit("the ") + attr + name)
        .when(~pl.col("_has_prev") & (pl.col("_gap_next") >= gap))
        .then(pl.lit("the ") + attr + name + pl.lit(" on the far left"))
        .when(~pl.col("_has_next") & (pl.col("_gap_prev") >= gap))
        .then(pl.lit("the ") + attr + name + pl.lit(" on the far right"))
        .when(pl.col("_is_largest"))
        .then(pl.lit("the largest ") + name)
        .otherwise(None)
    )
    return df.with_columns(text.alias("prompt_text")).filter(pl.col("prompt_text").is_not_null())
