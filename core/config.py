"""Stage settings as frozen dataclasses, written to and read from files one way.

Every run's resolved config is ``config_toml``'s text, read back by ``load_config`` (the file's
keys, then the flags the user gave): `train run` and `train sft` write it as ``config.toml`` in
their run folder, `curate score` as ``config.toml`` beside ``run.json`` (which keeps the run's
model fingerprint, prompt version and formulas), and `curate tier`, whose runs are rows rather than
folders, stores the same text in ``tier_runs.params``, as `train run` does in ``train_runs.config``.
TOML in those columns rather than JSON: one format and one reader (``config_values``) for every
run kind; the settings SQL filters on (easy, hard, per_dataset) have columns of their own. Rows
written before hold JSON, which ``config_values`` still reads.

The text: flat ``key = value`` lines (values as JSON literals, which TOML reads alike), None values
left out (a field left out reads back as its default, None for every optional field), a nested
config as a ``[table]`` after the flat keys.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path
from typing import Any, TypeVar

C = TypeVar("C")


def config_dict(cfg) -> dict[str, Any]:
    """The dataclass as plain data; nested dataclasses become dicts."""
    return dataclasses.asdict(cfg)


def config_toml(cfg, header: str = "") -> str:
    """The resolved config as TOML that ``load_config`` reads back (None values are left out)."""
    lines = [f"# {header}"] if header else []
    return "\n".join(lines + _toml_lines(config_dict(cfg))) + "\n"


def _toml_lines(values: dict[str, Any], table: str = "") -> list[str]:
    flat = [f"{k} = {_toml_value(v)}" for k, v in values.items() if v is not None and not isinstance(v, dict)]
    for k, v in values.items():
        if isinstance(v, dict):
            name = f"{table}.{k}" if table else k
            flat += ["", f"[{name}]", *_toml_lines(v, name)]
    return flat


def _toml_value(v: Any) -> str:
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str) and any(ord(c) > 0xFFFF for c in v):  # TOML's \U, not JSON's surrogate pair
        return '"' + "".join(json.dumps(c)[1:-1] if ord(c) <= 0xFFFF else f"\\U{ord(c):08X}" for c in v) + '"'
    return json.dumps(v)


def config_values(text: str) -> dict[str, Any]:
    """A stored config's values: ``config_toml``'s text, or the JSON object of an older row."""
    if text.lstrip().startswith("{"):
        return json.loads(text)
    return tomllib.loads(text)


def load_config(
    cls: type[C],
    path: str | Path | None = None,
    base: C | None = None,
    *,
    table: str | None = None,
    blank_is_none: tuple[str, ...] = (),
    **overrides,
) -> C:
    """``base`` (default: ``cls()``'s defaults) updated by a TOML file's keys (flat, or in a
    ``[table]``), then by ``overrides`` whose value is not None (the flags the user gave). Tuple
    fields accept a list or one string; a nested config's keys come as its own table; a
    ``blank_is_none`` field given as "" ends as None (a flag's "unset"). A bad file or key is a
    one-line ``ValueError``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {k: getattr(base, k) for k in fields} if base is not None else {}
    if path is not None:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{path}: not a readable TOML config: {e}") from None
        if table is not None:
            data = data.get(table, data)
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ValueError(f"{path}: unknown config keys {', '.join(unknown)}")
        for k, v in data.items():
            values[k] = _nested(fields[k], values.get(k), v, path) if isinstance(v, dict) else v
    values.update({k: v for k, v in overrides.items() if v is not None})
    for k in blank_is_none:
        if values.get(k) == "":
            values[k] = None
    for k in {f.name for f in fields.values() if "tuple" in str(f.type)} & set(values):
        values[k] = tuple(str(x) for x in values[k]) if not isinstance(values[k], str) else (values[k],)
    try:
        return cls(**values)
    except TypeError as e:
        raise ValueError(f"bad config: {e}") from None


def _nested(f: dataclasses.Field, current: Any, data: dict[str, Any], path: Path) -> Any:
    """A nested config's table: its keys over the current value (or the field's default)."""
    if current is None:
        current = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    if not dataclasses.is_dataclass(current):
        return data  # a plain table-valued setting
    unknown = sorted(set(data) - {g.name for g in dataclasses.fields(current)})
    if unknown:
        raise ValueError(f"{path}: unknown config keys {', '.join(f'{f.name}.{k}' for k in unknown)}")
    return dataclasses.replace(current, **data)
