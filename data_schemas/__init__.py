"""Every table the project writes, declared once as a pyarrow schema.

Writers cast to these schemas (``conform``), the DuckDB DDL is generated from them (``duckdb_ddl``)
and tests assert that every written file matches them exactly. Bump ``SCHEMA_VERSION`` when a
column changes meaning or type; the version travels in each Parquet file's metadata.

Boxes are always ``[x1, y1, x2, y2]`` float pixels of the original image, top-left origin,
exclusive right/bottom edge (area = (x2 - x1) * (y2 - y1)).
"""

from __future__ import annotations

import pyarrow as pa

SCHEMA_VERSION = 1


# List children are named "element", as Parquet names them, so a file read back equals its schema.
def _list(t: pa.DataType, size: int = -1) -> pa.DataType:
    return pa.list_(pa.field("element", t), size)


BOX = _list(pa.float64(), 4)  # fixed-size list: DOUBLE[4] in DuckDB, Array(Float64, 4) in polars
BOXES = _list(BOX)


def _schema(name: str, fields: list[pa.Field]) -> pa.Schema:
    return pa.schema(fields, metadata={"table": name, "schema_version": str(SCHEMA_VERSION)})


def _f(name: str, typ: pa.DataType, nullable: bool = True) -> pa.Field:
    return pa.field(name, typ, nullable=nullable)


S, I32, F64, B, TS = pa.string(), pa.int32(), pa.float64(), pa.bool_(), pa.timestamp("us", tz="UTC")

IMAGES = _schema(
    "images",
    [
        _f("image_id", S, False),  # "<dataset>/<split>/<source id>": stable across reruns
        _f("dataset", S, False),
        _f("split", S, False),
        _f("file_name", S, False),  # relative to image_root, as the source names it
        _f("image_root", S, False),  # folder the file name is relative to
        _f("width", I32, False),
        _f("height", I32, False),
        _f("weather", S),
        _f("timeofday", S),
        _f("scene", S),
        _f("source_id", S, False),
    ],
)

OBJECTS = _schema(
    "objects",
    [
        _f("object_id", S, False),  # "<image_id>#<source ann id or index>"
        _f("image_id", S, False),
        _f("dataset", S, False),
        _f("split", S, False),
        _f("category", S, False),
        _f("bbox", BOX, False),
        _f("area", F64, False),
        _f("iscrowd", B, False),
        _f("occluded", B),  # null: the source does not say
        _f("truncated", B),
        _f("corner_case", B),
        _f("ignored", B, False),
        _f("clipped", B, False),  # the source box crossed the image border and was clipped
        _f("source_id", S, False),
    ],
)

SAMPLES = _schema(
    "samples",
    [
        _f("sample_id", S, False),  # hash of dataset, image, task, targets and text: stable
        _f("dataset", S, False),
        _f("split", S, False),
        _f("image_id", S, False),
        _f("task", S, False),  # "rec": expression -> one box; "ground": category -> all its boxes
        _f("prompt_text", S, False),  # the expression (rec) or the category phrase (ground)
        _f("category", S),
        _f("boxes", BOXES, False),
        _f("object_ids", _list(S), False),
        _f("expr_source", S, False),  # "human" (annotated expression) or "template"
        # heuristic difficulty features (the paper's ablation scorer)
        _f("n_targets", I32, False),
        _f("rel_size", F64, False),  # mean target area / image area
        _f("min_rel_size", F64, False),
        _f("occlusion", F64),  # share of targets marked occluded; null if unknown
        _f("truncation", F64),
        _f("expr_tokens", I32, False),
        _f("expr_spatial", I32, False),  # spatial words ("left", "behind", ...)
        _f("expr_attr", I32, False),  # attribute words (colours, "occluded", "small", ...)
        _f("weather", S),
        _f("timeofday", S),
        _f("condition", S, False),  # "day", "night", "fog", "rain", "snow", "unknown"
    ],
)

REJECTS = _schema(
    "rejects",
    [
        _f("dataset", S, False),
        _f("split", S),  # null for whole-file problems
        _f("source", S, False),  # file the record came from (name inside the dataset root)
        _f("record_key", S, False),  # id or index of the record in that file
        _f("kind", S, False),  # "image", "object", "expression", "file"
        _f("reason", S, False),
        _f("detail", S, False),  # the raw record (JSON) and what was wrong with it
    ],
)

CONVERT_RUNS = _schema(
    "convert_runs",
    [
        _f("dataset", S, False),
        _f("split", S, False),
        _f("source", S, False),
        _f("started_at", TS, False),
        _f("finished_at", TS, False),
        _f("kind", S, False),
        _f("n_in", pa.int64(), False),
        _f("n_out", pa.int64(), False),
        _f("n_rejected", pa.int64(), False),
        _f("rejected_by_reason", S, False),  # JSON object reason -> count
        _f("options", S, False),  # JSON of the conversion options
        # appended history (rows are never deleted): the latest run per (dataset, split) is current
        _f("format", S),  # the reader (`curate convert FORMAT`); ``dataset`` is the name rows land under
        _f("replaced", S),  # JSON: rows per table this run replaced, and the runs that wrote them
    ],
)

SCORE_RUNS = _schema(
    "score_runs",
    [
        _f("run_id", S, False),
        _f("model", S, False),
        _f("model_fingerprint", S, False),
        _f("prompt_version", S, False),
        _f("n_samples", I32, False),
        _f("temperature", F64, False),
        _f("top_p", F64, False),
        _f("seed", pa.int64(), False),
        _f("started_at", TS, False),
        _f("finished_at", TS),
        _f("n_scored", pa.int64(), False),
        _f("formulas", S),  # JSON: the exact P_sem / S_diff definitions and their parameters
        _f("difficulty", S),  # the S_diff function (core.difficulty.DIFFICULTIES); null: older runs
        _f("truncated_share", F64),  # share of the run's answers cut at the token budget
    ],
)

_ROLLOUT_FIELDS = [
    _f("run_id", S, False),
    _f("sample_id", S, False),
    _f("k", I32, False),  # answer index 0..G-1
    _f("text", S, False),
    _f("parsed_ok", B, False),  # parsed and passed the sanitiser (see core/rewards.py)
    _f("boxes", BOXES, False),  # original-image pixels, clipped; empty when not parsed_ok
    _f("iou", F64, False),  # one-to-one matched IoU / max(#pred, #gt); 0 when not parsed_ok
    _f("mean_logprob", F64),
    _f("label_ok", B, False),  # the answer's label agrees with the sample (for P_sem)
    _f("n_tokens", I32, False),
    _f("fail_reason", S),  # parser / sanitiser reason when not parsed_ok
    _f("truncated", B),  # cut at the token budget before EOS; null: scored before it was kept
]
ROLLOUTS = _schema("rollouts", _ROLLOUT_FIELDS)
# what a scoring worker writes to workspace/scores/<run_id>/part-*.parquet: rollouts plus one row
# per skipped sample (k = -1, skip_reason set)
ROLLOUT_PARTS = _schema("rollout_parts", [*_ROLLOUT_FIELDS, _f("skip_reason", S)])

SCORE_SKIPS = _schema(
    "score_skips",
    [
        _f("run_id", S, False),
        _f("sample_id", S, False),
        _f("reason", S, False),  # missing_image, corrupt_image: ..., empty_prompt
    ],
)

SCORES = _schema(
    "scores",
    [
        _f("run_id", S, False),
        _f("sample_id", S, False),
        _f("n_samples", I32, False),
        _f("iou_mean", F64, False),
        _f("iou_var", F64, False),
        _f("iou_max", F64, False),
        _f("format_rate", F64, False),
        _f("p_sem", F64, False),
        _f("s_diff", F64, False),
        # curate/label_quality.py; null in runs folded before it was kept (appended: older databases
        # get the columns on their next writable open)
        _f("label_quality", F64),  # in [0, 1], lower = the annotation likelier wrong
        _f("label_issue", S),  # location / label / missing; null: no disagreement
    ],
)

TIERS = _schema(
    "tiers",
    [
        _f("run_id", S, False),  # the score run the tiers were cut from
        _f("sample_id", S, False),
        _f("tier", S, False),  # easy / medium / hard
        _f("s_diff", F64, False),  # the model's S_diff (whichever scorer ranked the tiers)
        _f("rank", pa.int64(), False),  # 1 = easiest in its pool, by the scorer's difficulty
        _f("kept", B, False),
        _f("filter_reason", S),  # null when kept; label_noise, no_signal_right, no_signal_wrong (a flag)
        _f("scorer", S, False),  # "model" (S_diff) or "heuristic" (h_diff): one row set per (run_id, scorer)
        _f("dataset", S, False),
        _f("pool", S, False),  # the quantiles' population: the dataset, or "all" when pooled
        _f("h_diff", F64, False),  # heuristic composite difficulty in [0, 1] (see curate/tier.py)
        # the evidence the filters read, from the run's rollouts
        _f("iou_min", F64, False),
        _f("consensus", F64),  # mean pairwise IoU between the parsed answers; null if < 2 parsed
        _f("confidence", F64),  # mean exp(mean_logprob) of the parsed answers; null if unknown
        _f("reward_std", F64),  # std of the answers' GRPO rewards (no signal: below ZERO_SPREAD)
    ],
)

TIER_RUNS = _schema(
    "tier_runs",
    [
        _f("run_id", S, False),
        _f("scorer", S, False),
        _f("created_at", TS, False),
        _f("easy", F64, False),
        _f("hard", F64, False),
        _f("per_dataset", B, False),
        _f("n_in", pa.int64(), False),  # scored samples of the run = n_kept + n_flagged
        _f("n_kept", pa.int64(), False),
        _f("n_flagged", pa.int64(), False),
        _f("flagged_by_reason", S, False),  # JSON object reason -> count
        _f("spearman", F64),  # rank correlation of model S_diff and heuristic h_diff (all rows)
        _f("params", S, False),  # the resolved TierConfig: config.toml text (core/config.py; older rows JSON)
        _f("digest", S, False),  # hash of the inputs and params: a rerun with the same digest is a no-op
        _f("difficulty", S),  # the score run's S_diff function (score_runs.difficulty)
        _f("formula", S),  # what ranked the tiers: the run's S_diff formula, or h_diff's (--by heuristic)
    ],
)

MANIFEST = _schema(
    "manifest",
    [
        _f("sample_id", S, False),
        _f("dataset", S, False),
        _f("split", S, False),
        _f("task", S, False),
        _f("image_path", S, False),
        _f("width", I32, False),
        _f("height", I32, False),
        _f("prompt_text", S, False),
        _f("category", S),
        _f("boxes", BOXES, False),
        _f("tier", S, False),
        _f("s_diff", F64, False),
        _f("stage", I32, False),
        _f("weight", F64, False),
    ],
)

# ---- `train run`'s record (train/online.py): what each step trained on and what it made of it
TRAIN_ROLLOUTS = _schema(
    "train_rollouts",
    [
        _f("run_id", S, False),  # the training run (its folder under workspace/runs)
        _f("step", I32, False),  # 1-based optimizer step that sampled the group (metrics.jsonl's step)
        _f("sample_id", S, False),
        _f("k", I32, False),  # answer index among the sample's answers at that step (0..G-1; a sample
        # drawn twice in one step continues G..2G-1), so (run_id, step, sample_id, k) is unique
        _f("text", S, False),
        _f("parsed_ok", B, False),
        _f("boxes", BOXES, False),  # original-image pixels, clipped; empty when not parsed_ok
        _f("iou", F64, False),
        _f("mean_logprob", F64),  # the sampling policy's mean token log-prob (raw, as scoring records)
        _f("reward", F64),  # alpha * IoU + beta * format; null: unscorable
        _f("advantage", F64, False),  # the group-standardised advantage the loss used (0 without spread)
        _f("slot", I32, False),  # the prompt's position in the step's global batch
        _f("format", F64, False),
        _f("label_ok", B, False),  # the answer's label agrees with the sample (for P_sem)
        _f("n_tokens", I32, False),
        _f("truncated", B, False),  # cut at the token budget before EOS
    ],
)

TRAIN_DIFFICULTY = _schema(
    "train_difficulty",
    [
        # the online state's history: one row per (run, step, sample) whose state changed at that
        # step (step 0: every sample of the run, at its offline prior); the latest row is the state
        _f("run_id", S, False),
        _f("step", I32, False),
        _f("sample_id", S, False),
        _f("dataset", S, False),
        _f("offline_s_diff", F64, False),  # the prior: the manifest's S_diff
        _f("offline_tier", S, False),
        _f("online_s_diff", F64, False),  # recency-weighted S_diff (docs/training.md)
        _f("online_iou_mean", F64),  # recency-weighted statistics of the groups; null before the first
        _f("online_iou_var", F64),
        _f("online_p_sem", F64),
        _f("n_updates", I32, False),
        _f("last_step", I32, False),  # the step of the last update (0: never trained on)
        _f("tier", S, False),  # the current tier (online: re-tiered at boundaries; offline: the manifest's)
        _f("status", S, False),  # active, deferred or quarantined
        _f("reason", S),  # why deferred / quarantined
        _f("deferred_until", I32),  # deferred: first step it may be drawn again
        _f("n_deferrals", I32, False),  # deferrals in a row (reset by a group with signal)
        _f("zero_streak", I32, False),  # groups in a row without learning signal
        _f("rollouts_saved", F64, False),  # expected answers not sampled while deferred, so far
        # this step's group, when the row is an update (null otherwise)
        _f("group_iou_mean", F64),
        _f("group_iou_var", F64),
        _f("group_p_sem", F64),
        _f("group_s_diff", F64),
        _f("group_zero_spread", B),
        _f("group_consensus", F64),  # mean pairwise IoU of the parsed answers; null if < 2 parsed
    ],
)

TRAIN_EVENTS = _schema(
    "train_events",
    [
        _f("run_id", S, False),
        _f("step", I32, False),
        _f("sample_id", S, False),
        _f("event", S, False),  # promote, demote, defer, retry, quarantine
        _f("from_tier", S),
        _f("to_tier", S),
        _f("s_diff", F64),  # the online S_diff when it happened
        _f("reason", S),
    ],
)

TRAIN_RUNS = _schema(
    "train_runs",
    [
        _f("run_id", S, False),
        _f("curriculum", S, False),  # offline or online
        _f("model", S, False),
        _f("max_steps", I32, False),
        _f("group_size", I32, False),
        _f("steps_recorded", I32, False),  # the last step whose groups are in train_rollouts
        _f("folded_at", TS, False),
        _f("config", S, False),  # the resolved config (TOML)
    ],
)

TABLES: dict[str, pa.Schema] = {
    s.metadata[b"table"].decode(): s
    for s in (
        IMAGES,
        OBJECTS,
        SAMPLES,
        REJECTS,
        CONVERT_RUNS,
        SCORE_RUNS,
        ROLLOUTS,
        SCORES,
        SCORE_SKIPS,
        TIERS,
        TIER_RUNS,
        MANIFEST,
        TRAIN_ROLLOUTS,
        TRAIN_DIFFICULTY,
        TRAIN_EVENTS,
        TRAIN_RUNS,
    )
}

# Tables whose rows belong to one dataset: a conversion replaces exactly its dataset's rows
# (of the splits it holds), except ``convert_runs``, the history it appends to.
PER_DATASET = ("images", "objects", "samples", "rejects", "convert_runs")


def conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """Select and cast ``table``'s columns to ``schema`` (order, types, nullability, metadata).

    Raises ``ValueError`` naming the column when a column is missing or a non-nullable one holds
    nulls: a writer bug must never produce a file that silently differs from its schema.
    """
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise ValueError(f"table {schema.metadata[b'table'].decode()}: missing columns {missing}")
    cols = []
    for field in schema:
        col = table.column(field.name)
        if not field.nullable and col.null_count:
            raise ValueError(
                f"table {schema.metadata[b'table'].decode()}: column {field.name} has {col.null_count} nulls"
            )
        cols.append(col.cast(field.type) if col.type != field.type else col)
    return pa.Table.from_arrays(cols, schema=schema)


def _duck_type(t: pa.DataType) -> str:
    if pa.types.is_fixed_size_list(t):
        return f"{_duck_type(t.value_type)}[{t.list_size}]"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return f"{_duck_type(t.value_type)}[]"
    if pa.types.is_timestamp(t):
        return "TIMESTAMPTZ" if t.tz else "TIMESTAMP"
    simple = {
        pa.string(): "VARCHAR",
        pa.large_string(): "VARCHAR",
        pa.int32(): "INTEGER",
        pa.int64(): "BIGINT",
        pa.float64(): "DOUBLE",
        pa.float32(): "FLOAT",
        pa.bool_(): "BOOLEAN",
    }
    if t in simple:
        return simple[t]
    raise TypeError(f"no DuckDB type for {t}")


def duckdb_add_columns(name: str, existing: list[str]) -> list[str]:
    """``ALTER TABLE`` statements that bring a table created by an older version up to its schema:
    columns are only ever appended, nullable, so an old table whose columns are a prefix of the
    schema gets the missing ones (null in its old rows). Anything else is left alone (and fails on
    write with the table's name)."""
    schema = TABLES[name]
    if len(existing) >= len(schema) or existing != schema.names[: len(existing)]:
        return []
    new = list(schema)[len(existing) :]
    if any(not f.nullable for f in new):
        return []
    return [f'ALTER TABLE "{name}" ADD COLUMN "{f.name}" {_duck_type(f.type)}' for f in new]


def duckdb_ddl(name: str) -> str:
    """``CREATE TABLE IF NOT EXISTS`` for one table, generated from its pyarrow schema."""
    schema = TABLES[name]
    cols = ",\n  ".join(f'"{f.name}" {_duck_type(f.type)}{"" if f.nullable else " NOT NULL"}' for f in schema)
    return f'CREATE TABLE IF NOT EXISTS "{name}" (\n  {cols}\n)'
