"""Finished runs kept in a store (pipelines.reproduce.carry): what lets a reproduction span sessions."""

from __future__ import annotations

import gzip
import json

import pytest

from pipelines.reproduce import carry


def _finished(work, name="curriculum-s0", key="k1"):
    """A work folder holding one finished job, as run_job leaves it."""
    evals = {}
    for which in ("test", "val"):
        path = work / "evals" / f"{name}-{which}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(
            json.dumps({"overall": {"miou": 0.25 if which == "test" else 0.3}, "samples": [1, 2]})
        )
        evals[which] = str(path)
    rec = {"job": {"name": name}, "key": key, "metrics": [{"step": 1, "loss": 0.5}], "evals": evals}
    (work / "jobs").mkdir(parents=True, exist_ok=True)
    (work / "jobs" / f"{name}.json").write_text(json.dumps(rec))
    return rec


def test_a_kept_run_comes_back_in_a_new_work_folder_under_its_key(tmp_path):
    work, store, clone = tmp_path / "work", tmp_path / "store", tmp_path / "clone"
    rec = _finished(work)
    carry.save(work, store, "curriculum-s0")
    assert carry.restore(clone, store, "curriculum-s0", "k1")
    back = json.loads((clone / "jobs" / "curriculum-s0.json").read_text())
    assert back["key"] == "k1" and back["metrics"] == rec["metrics"]
    assert back["carried"] == str(carry.bundle_path(store, "curriculum-s0"))
    assert (clone / "jobs" / "curriculum-s0.key").read_text() == "k1"
    for which in ("test", "val"):  # the evaluations, in the new folder, with the same content
        assert back["evals"][which] == str(clone / "evals" / f"curriculum-s0-{which}.json")
        assert json.loads((clone / "evals" / f"curriculum-s0-{which}.json").read_text()) == json.loads(
            (work / "evals" / f"curriculum-s0-{which}.json").read_text()
        )


def test_another_key_or_no_bundle_restores_nothing(tmp_path):
    work, store, clone = tmp_path / "work", tmp_path / "store", tmp_path / "clone"
    _finished(work)
    carry.save(work, store, "curriculum-s0")
    assert not carry.restore(clone, store, "curriculum-s0", "k2")  # another start, plan or setting
    assert not carry.restore(clone, store, "random-s0", "k1")
    assert not clone.exists()


def test_the_grounding_checkpoint_is_kept_with_its_run(tmp_path):
    work, store, clone = tmp_path / "work", tmp_path / "store", tmp_path / "clone"
    _finished(work, "grounding")
    model = work / "ws" / "runs" / "grounding" / "model"
    model.mkdir(parents=True)
    (model / "config.json").write_text("{}")
    (model / "model.safetensors").write_bytes(b"weights-1")
    carry.save(work, store, "grounding", model)
    (model / "model.safetensors").write_bytes(b"weights-2")
    carry.save(work, store, "grounding", model)  # a rerun replaces the kept weights
    assert (carry.model_path(store, "grounding") / "model.safetensors").read_bytes() == b"weights-2"
    assert not [p for p in store.iterdir() if p.name.startswith(".")]  # no temporary folder left
    target = clone / "ws" / "runs" / "grounding" / "model"
    assert carry.restore(clone, store, "grounding", "k1", target)
    assert (target / "model.safetensors").read_bytes() == b"weights-2"
    # a bundle without its model folder does not stand in for the grounding stage
    _finished(work, "grounding-sft")
    carry.save(work, store, "grounding-sft")
    assert not carry.restore(clone, store, "grounding-sft", "k1", clone / "elsewhere")


def test_a_damaged_bundle_is_one_error_naming_its_file(tmp_path):
    store = tmp_path / "store"
    store.mkdir()
    carry.bundle_path(store, "sft-s0").write_bytes(b"not gzip")
    with pytest.raises(ValueError, match=r"sft-s0\.json\.gz: not a kept run"):
        carry.read(store, "sft-s0")
    carry.bundle_path(store, "sft-s1").write_bytes(gzip.compress(json.dumps({"format": 99}).encode()))
    with pytest.raises(ValueError, match=r"sft-s1\.json\.gz: not a kept run .*format 99"):
        carry.read(store, "sft-s1")


def test_the_full_edition_keeps_runs_beside_its_report_and_the_quick_one_nowhere(monkeypatch, tmp_path):
    """`python -m pipelines.reproduce`: the store is <out>/runs for the full edition, none with
    --quick unless --store names one, and --no-keep turns it off."""
    from pipelines.reproduce import run

    seen = []
    monkeypatch.setattr(run, "reproduce", lambda *a, **k: seen.append(a[7]) or 0)
    out = tmp_path / "results"
    assert run.main(["--budget", "settings", "--out", str(out)]) == 0
    assert run.main(["--budget", "settings", "--out", str(out), "--no-keep"]) == 0
    assert run.main(["--quick"]) == 0
    assert run.main(["--quick", "--store", str(tmp_path / "s")]) == 0
    assert seen == [out / "runs", None, None, tmp_path / "s"]


def test_a_kept_grounding_run_without_its_model_folder_is_kept_again(tmp_path):
    """The next invocation's backfill (``run._store_run``) keeps a finished run once per key, and
    again where the grounding checkpoint's folder is missing from the store."""
    from rich.console import Console

    from pipelines.reproduce import run

    work, store = tmp_path / "work", tmp_path / "store"
    _finished(work, "grounding")
    model = run.grounding_model(work)
    model.mkdir(parents=True)
    (model / "model.safetensors").write_bytes(b"weights-1")
    job = run.grounding_jobs(run.QUICK)[0]
    console = Console(file=open(tmp_path / "log.txt", "w"))
    carry.save(work, store, "grounding")  # a bundle, but no model folder
    run._store_run(work, store, job, "k1", console)
    assert (carry.model_path(store, "grounding") / "model.safetensors").read_bytes() == b"weights-1"
    bundle = carry.bundle_path(store, "grounding").stat().st_mtime_ns
    run._store_run(work, store, job, "k1", console)  # kept under that key: nothing written
    assert carry.bundle_path(store, "grounding").stat().st_mtime_ns == bundle
