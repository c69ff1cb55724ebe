"""Stage settings as frozen dataclasses, written to and read from files one way.

``config_dict`` is a config as plain data (nested configs as tables, tuples as lists): what `curate
score` keeps in ``run.json``, `curate tier` in ``tier_runs.params`` and `train sft` in
``sft_config.json``. ``config_toml`` / ``load_config`` are the TOML round trip of `train run`
(``config.toml``, passed back with ``--config``): the file's keys, then the flags the user gave.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any, TypeVar

C = TypeVar("C")


def config_dict(cfg) -> dict[str, Any]:
    """The dataclass as plain data; nested dataclasses become dicts."""
    return dataclasses.asdict(cfg)


def config_json(cfg) -> str:
    return json.dumps(config_dict(cfg), indent=2)


def config_toml(cfg, header: str = "") -> str:
    """Flat TOML that ``load_config`` reads back (None values are left out)."""
    lines = [f"# {header}"] if header else []
    for k, v in config_dict(cfg).items():
        if v is None:
            continue
        lines.append(f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}")
    return "\n".join(lines) + "\n"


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
    fields accept a list or one string; a ``blank_is_none`` field given as "" ends as None (a flag's
    "unset"). A bad file or key is a one-line ``ValueError``."""
    values = dataclasses.asdict(base) if base is not None else {}
    if path is not None:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{path}: not a readable TOML config: {e}") from None
        if table is not None:
            data = data.get(table, data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{path}: unknown config keys {', '.join(unknown)}")
        values.update(data)
    values.update({k: v for k, v in overrides.items() if v is not None})
    for k in blank_is_none:
        if values.get(k) == "":
            values[k] = None
    for k in {f.name for f in dataclasses.fields(cls) if "tuple" in str(f.type)} & set(values):
        values[k] = tuple(str(x) for x in values[k]) if not isinstance(values[k], str) else (values[k],)
    try:
        return cls(**values)
    except TypeError as e:
        raise ValueError(f"bad config: {e}") from None
