"""Finished runs kept beside the report, so that a reproduction spans sessions and clones.

A full edition takes longer than one session of its CPU machine, and a work folder
(``workspace/reproduce``, half a gigabyte of checkpoints) is not committed. What a report needs of
a finished run is small: its record (``jobs/<name>.json``: job, key, per-step metrics) and its
evaluations (``evals/<name>-<which>.json``). ``save`` bundles them into one gzip'd JSON file in
the store (``pipelines/results/runs/<name>.json.gz``), and ``restore`` writes them back into a new
work folder when the job's key (``run.job_key``: its start's fingerprint, its manifests' content, the
settings) is the one the bundle was made with; any other key leaves the bundle unused, and the job
runs. The grounding run also keeps its model folder (``<name>-model/``), the start every compared
run's key is taken from: without it a new clone would retrain the grounding stage first.

Bundles are data: JSON read with ``json``, a model folder's files copied, never code loaded.
"""

from __future__ import annotations

import gzip
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

from core.workspace import write_file_atomic

FORMAT = 1


def store_folder(store: Path | None, keep: bool, quick: bool, out: Path) -> Path | None:
    """Where a command (the reproduction, the gate) keeps its finished runs: ``store`` where given,
    else ``<out>/runs`` unless ``quick``; none with ``keep`` off (``--no-keep``)."""
    if not keep:
        return None
    return store if store is not None or quick else out / "runs"


def bundle_path(store: Path, name: str) -> Path:
    return store / f"{name}.json.gz"


def model_path(store: Path, name: str) -> Path:
    return store / f"{name}-model"


def save(work: Path, store: Path, name: str, model_dir: Path | None = None) -> Path:
    """Bundle the finished job ``name`` of ``work`` (its record and evaluations) into ``store``,
    atomically; with ``model_dir``, also a copy of that model folder (replacing an older one).
    Returns the bundle's path."""
    rec = json.loads((work / "jobs" / f"{name}.json").read_text())
    evals = {which: json.loads(Path(p).read_text()) for which, p in rec.get("evals", {}).items()}
    payload = {"format": FORMAT, "record": rec, "evals": evals}
    data = gzip.compress(json.dumps(payload, sort_keys=True, allow_nan=False).encode(), mtime=0)
    if model_dir is not None:
        dest = model_path(store, name)
        store.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=store))
        old = store / f".{dest.name}.old"
        try:
            for f in sorted(p for p in model_dir.iterdir() if p.is_file()):
                shutil.copy2(f, tmp / f.name)
            shutil.rmtree(old, ignore_errors=True)
            if dest.exists():
                dest.rename(old)  # a crash from here on leaves the old folder or the new one
            tmp.rename(dest)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.rmtree(old, ignore_errors=True)
    return write_file_atomic(bundle_path(store, name), data)


def read(store: Path, name: str) -> dict[str, Any] | None:
    """The bundle of ``name`` in ``store`` (None where there is none). A ValueError naming the file
    where it is not a bundle this code wrote."""
    path = bundle_path(store, name)
    if not path.is_file():
        return None
    try:
        payload = json.loads(gzip.decompress(path.read_bytes()))
        if payload["format"] != FORMAT:
            raise ValueError(f"format {payload['format']!r}, expected {FORMAT}")
        if not isinstance(payload["record"]["key"], str) or not isinstance(payload["evals"], dict):
            raise ValueError("no key or no evaluations")
    except (OSError, EOFError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: not a kept run ({type(e).__name__}: {e})") from None
    return payload


def restore(
    work: Path, store: Path, name: str, key: str, model_dir: Path | None = None
) -> dict[str, Any] | None:
    """Write the bundle of ``name`` back into ``work`` (record, key file, evaluations, and with
    ``model_dir`` its kept model folder there) when it was made under ``key``, and return the
    record as written; None, touching nothing, where there is no bundle, it has another key, or
    ``model_dir`` is asked for and none was kept. The record says where it came from (``carried``)."""
    payload = read(store, name)
    if payload is None or payload["record"]["key"] != key:
        return None
    kept = model_path(store, name)
    if model_dir is not None and not kept.is_dir():
        return None
    rec = dict(payload["record"])
    paths = {}
    for which, result in sorted(payload["evals"].items()):
        path = work / "evals" / f"{name}-{which}.json"
        write_file_atomic(path, json.dumps(result, indent=2, allow_nan=False) + "\n")
        paths[which] = str(path)
    if model_dir is not None:
        if model_dir.exists():
            shutil.rmtree(model_dir)
        shutil.copytree(kept, model_dir)
    rec["evals"], rec["carried"] = paths, str(bundle_path(store, name))
    write_file_atomic(work / "jobs" / f"{name}.key", key)
    write_file_atomic(work / "jobs" / f"{name}.json", json.dumps(rec, indent=1, allow_nan=False) + "\n")
    return rec
