"""`train sft` and the training data layer: schedule, manifests, a real tiny model learning."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

import data_schemas as ds
from core.models.backend import load_backend
from core.models.fake import FakeBackend
from core.models.tinymodel import build_tiny
from core.workspace import Workspace
from curate.manifest import ManifestConfig, build, write
from train.cli import app
from train.curriculum import CurriculumSampler, from_examples, load_curriculum
from train.data import DataError, from_workspace, load_manifest
from train.losses import lr_at
from train.sft import SFTConfig, sft_loss, snapshots, train_sft


def test_warmup_then_cosine_by_hand():
    total, peak = 100, 1.0
    assert lr_at(0, total, peak) == pytest.approx(0.1)  # 10 warm-up steps: 1/10 of the peak
    assert lr_at(9, total, peak) == pytest.approx(1.0)
    assert lr_at(10, total, peak) == pytest.approx(1.0)
    assert lr_at(55, total, peak) == pytest.approx(0.5)  # halfway through the cosine
    assert lr_at(100, total, peak) == pytest.approx(0.0, abs=1e-12)
    assert lr_at(50, total, peak, warmup_frac=0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.5)))


def test_rows_in_hand_are_drawn_by_weight_and_the_sampler_resumes(sample_workspace):
    rows = from_workspace(sample_workspace, "coda", None)[:4]
    rows = [
        r.__class__(**{**r.__dict__, "weight": w}) for r, w in zip(rows, [0.0, 1.0, 1.0, 2.0], strict=True)
    ]
    s = CurriculumSampler(from_examples(rows, 10), seed=1)
    batch = s.draw(0, 4000)
    counts = {r.sample_id: sum(b.sample_id == r.sample_id for b in batch) for r in rows}
    assert counts[rows[0].sample_id] == 0
    assert counts[rows[3].sample_id] == pytest.approx(2000, rel=0.1)
    state = s.state()
    a = [b.sample_id for b in s.draw(5, 20)]
    s.load_state(state)
    assert [b.sample_id for b in s.draw(5, 20)] == a


def tiered_rows(ws) -> pl.DataFrame:
    """RefCOCO (grounding) + CODA + BDD100K rows tiered by position, as `curate tier` writes them."""
    rows = (
        from_workspace(ws, "refcoco", "train")[:10]
        + from_workspace(ws, "coda", None)[:30]
        + from_workspace(ws, "bdd100k", "train")[:30]
    )
    df = pl.DataFrame([r.__dict__ for r in rows]).drop("tier", "stage", "weight")
    rank = pl.int_range(pl.len()).over("dataset") + 1
    tier = (
        pl.when(rank <= 12)
        .then(pl.lit("easy"))
        .when(rank <= 21)
        .then(pl.lit("medium"))
        .otherwise(pl.lit("hard"))
    )
    return df.with_columns(
        rank.alias("rank"),
        pl.col("dataset").alias("pool"),
        pl.lit(True).alias("kept"),
        pl.lit(None, pl.String).alias("filter_reason"),
        tier.alias("tier"),
    )


@pytest.mark.slow
def test_sft_draws_the_prompts_grpo_draws_from_the_same_plan(sample_workspace, tmp_path, monkeypatch):
    # Same plan, steps, seed and prompts per step: the SFT baseline trains on the very prompts a
    # GRPO run samples (the grounding stage 10% of the steps, the CODA share 60% -> 80%), not on
    # every stage's rows pooled (which gave RefCOCO a quarter of the draws).
    import train.sft as sft

    mcfg = ManifestConfig(total_steps=100, recompose_every=10, grounding_steps=10)
    plan = write(Workspace(tmp_path / "ws"), build(tiered_rows(sample_workspace), mcfg)).out_dir / "plan.json"
    steps, per_step, seed = 40, 4, 3
    grpo = CurriculumSampler(load_curriculum(plan, (), steps), seed)
    grpo_draws = [[e.sample_id for e in grpo.draw(step, per_step)] for step in range(steps)]
    seen = []

    def record(backend, batch, **_):
        seen.append([e.sample_id for e in batch])
        p = next(backend.model.parameters())
        return p.sum() * 0.0 + 1.0, 1

    monkeypatch.setattr(sft, "sft_loss", record)
    cfg = sft.SFTConfig(out=str(tmp_path / "sft"), steps=steps, batch_size=per_step, seed=seed, log_every=100)
    sft.train_sft(load_curriculum(plan, (), steps), cfg, backend=load_backend("tiny"), log=lambda *_: None)
    assert seen == grpo_draws
    ref = [sum(i.startswith("refcoco") for i in ids) for ids in seen]
    assert sum(ref[:4]) == 4 * per_step and sum(ref[4:]) == 0  # stage 0: the first 10% of the steps
    rows = [json.loads(x) for x in (tmp_path / "sft" / "metrics.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in rows[:5]] == [0, 0, 0, 0, 1]


def test_sft_cli_wants_one_source_and_fails_in_one_line(sample_workspace, tmp_path):
    runner = CliRunner()
    ws = ["-w", str(sample_workspace.root)]
    for args, msg in (
        ([], "one of them"),
        (["--plan", str(tmp_path / "p.json"), "--dataset", "coda"], "one of them"),
        (["--plan", str(tmp_path / "p.json")], "plan not found"),
    ):
        res = runner.invoke(app, ["sft", *args, *ws])
        assert res.exit_code == 1 and msg in res.output and "Traceback" not in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1


def manifest_table(rows):
    return pa.Table.from_pylist([r.__dict__ for r in rows], schema=ds.MANIFEST)


def test_manifest_errors_are_one_line(sample_workspace, tmp_path):
    rows = from_workspace(sample_workspace, "coda", None)[:3]
    good = tmp_path / "m.parquet"
    pq.write_table(manifest_table(rows), good)
    assert [r.sample_id for r in load_manifest(good)] == [r.sample_id for r in rows]
    bad = tmp_path / "cols.parquet"
    pq.write_table(manifest_table(rows).drop(["boxes", "tier"]), bad)
    with pytest.raises(DataError, match="lacks columns boxes, tier"):
        load_manifest(bad)
    gone = tmp_path / "gone.parquet"
    pq.write_table(
        manifest_table([rows[0].__class__(**{**rows[0].__dict__, "image_path": "/no/img.jpg"})]), gone
    )
    with pytest.raises(DataError, match="1 of 1 images missing"):
        load_manifest(gone)
    with pytest.raises(DataError, match="manifest not found"):
        load_manifest(tmp_path / "none.parquet")


@pytest.fixture(scope="module")
def tiny_internvl(tmp_path_factory):
    return build_tiny("internvl", tmp_path_factory.mktemp("tiny"), seed=0, init_std=0.02)


@pytest.mark.slow
def test_sft_learns_the_answer_format_on_a_fixed_batch(sample_workspace, tiny_internvl, tmp_path):
    rows = from_workspace(sample_workspace, "refcoco", "train")[:4]
    backend = load_backend(str(tiny_internvl))
    with torch.no_grad():
        before = sft_loss(backend, rows)[0].item()
    cfg = SFTConfig(
        model=str(tiny_internvl), out=str(tmp_path / "sft"), steps=25, batch_size=4, lr=3e-3, log_every=100
    )
    out = train_sft(rows, cfg, backend=backend, log=lambda *_: None)
    trained = load_backend(str(out))  # the saved folder reloads as a model
    with torch.no_grad():
        after = sft_loss(trained, rows)[0].item()
    assert after < 0.5 * before, (before, after)
    assert out == tmp_path / "sft" / "model" and (out.parent / "metrics.jsonl").read_text().count("\n") == 25


def test_sft_refuses_the_fake_backend(sample_workspace, tmp_path):
    rows = from_workspace(sample_workspace, "coda", None)[:2]
    with pytest.raises(ValueError, match="transformers model"):
        train_sft(rows, SFTConfig(out=str(tmp_path)), backend=FakeBackend())


def test_each_sft_run_has_its_own_folder_and_a_finished_one_is_kept(fresh_workspace):
    root = fresh_workspace.root / "runs" / "sft"
    args = ["sft", "--model", "tiny", "--dataset", "cctsdb", "--steps", "1", "--batch-size", "1"]
    args += ["-w", str(fresh_workspace.root)]
    for _ in range(2):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 0, res.output
    runs = sorted(root.iterdir())
    assert len(runs) == 2 and all(p.name.startswith("sft-") for p in runs)
    for p in runs:
        assert (p / "model" / "config.json").is_file() and tomllib.loads((p / "config.toml").read_text())[
            "out"
        ] == str(p)
        assert (p / "metrics.jsonl").read_text().count("\n") == 1
    res = CliRunner().invoke(app, [*args, "--run-id", "demo"])
    assert res.exit_code == 0 and f"saved {root / 'demo' / 'model'}" in res.output.replace("\n", "")
    weights = root / "demo" / "model" / "model.safetensors"
    before = weights.stat().st_mtime_ns
    res = CliRunner().invoke(app, [*args, "--run-id", "demo"])
    assert res.exit_code == 1 and "SFT run demo is finished" in res.output and "--overwrite" in res.output
    assert len(res.output.strip().splitlines()) == 1 and weights.stat().st_mtime_ns == before
    assert CliRunner().invoke(app, [*args, "--run-id", "demo", "--overwrite"]).exit_code == 0
    assert weights.stat().st_mtime_ns != before and not (root / "demo" / "model.tmp").exists()
    # a run that fails before writing anything leaves no folder behind
    assert CliRunner().invoke(app, [*args[:2], "fake", *args[3:]]).exit_code == 1
    assert len(list(root.iterdir())) == 3


def test_soft_coordinate_sft_trains_base_refer_on_the_loss_it_was_built_with(sample_workspace, tmp_path):
    """``coord_sigma`` > 0: each coordinate token's target is a Gaussian over the coordinate tokens
    (the build's ``soft_coordinate_nll``); 0 is plain cross-entropy; a run at sigma 15 lowers that
    loss on its batch, and a model writing coordinates in digits is refused in one line."""
    from core.models.sampling import completion_logits
    from core.samples import requests_for
    from train.losses import soft_coordinate_nll
    from train.sft import answer_tokens, coordinate_ids, pad_right

    rows = from_workspace(sample_workspace, "coda", None)[:4]
    backend = load_backend("base-refer")
    coord_ids = coordinate_ids(backend.tokenizer)
    assert len(coord_ids) == 1001
    with torch.no_grad():
        plain = sft_loss(backend, rows)[0].item()
        soft = sft_loss(backend, rows, coord_sigma=15.0, coord_ids=coord_ids)[0].item()
        inputs, sizes = backend.prepare(requests_for(rows))
        ids, mask = pad_right(answer_tokens(backend, rows, sizes), backend.pad_id)
        logits = completion_logits(backend.model, inputs, ids, mask, 1)
        by_hand = soft_coordinate_nll(logits, ids, mask, coord_ids, 15.0)[0].item()
        assert sft_loss(backend, rows, coord_sigma=0.0)[0].item() == pytest.approx(plain)
    assert soft == pytest.approx(by_hand, rel=1e-5) and soft != pytest.approx(plain, rel=1e-3)
    cfg = SFTConfig(
        model="base-refer",
        out=str(tmp_path / "soft"),
        steps=6,
        batch_size=4,
        lr=1e-3,
        log_every=100,
        coord_sigma=15.0,
    )
    out = train_sft(rows, cfg, backend=backend, log=lambda *_: None)
    with torch.no_grad():
        after = sft_loss(load_backend(str(out)), rows, coord_sigma=15.0, coord_ids=coord_ids)[0].item()
    assert after < soft, (soft, after)
    assert tomllib.loads((out.parent / "config.toml").read_text())["coord_sigma"] == 15.0
    with pytest.raises(ValueError, match="writes each coordinate 0-1000 as one token"):
        coordinate_ids(load_backend("tiny").tokenizer)


def test_sft_snapshots_hold_the_model_at_their_step_and_a_new_try_clears_old_ones(
    sample_workspace, tiny_internvl, tmp_path
):
    """The gate's SFT val curve reads these: each snapshot is the model after its step, reloadable,
    and differs from the end; a run trained again keeps none of the earlier try's."""
    rows = from_workspace(sample_workspace, "refcoco", "train")[:4]
    cfg = SFTConfig(
        model=str(tiny_internvl), out=str(tmp_path / "sft"), steps=4, batch_size=4, lr=3e-3, snapshot_every=2
    )
    out = train_sft(rows, cfg, log=lambda *_: None)
    kept = snapshots(tmp_path / "sft")
    assert [p.name for p in kept] == ["step-000002"]  # none at the last step: that is model/
    mid, end = load_backend(str(kept[0] / "model")), load_backend(str(out))
    with torch.no_grad():
        losses = [sft_loss(b, rows)[0].item() for b in (mid, end)]
    assert losses[1] < losses[0]  # two more steps on the same batch fit it better
    stale = tmp_path / "sft" / "snapshots" / "step-000003" / "model"
    stale.mkdir(parents=True)
    train_sft(rows, replace(cfg, snapshot_every=0), log=lambda *_: None, overwrite=True)
    assert snapshots(tmp_path / "sft") == [] and not stale.exists()
    assert snapshots(tmp_path / "none") == []
    with pytest.raises(ValueError, match="snapshot_every -1"):
        train_sft(rows, replace(cfg, snapshot_every=-1), backend=end, overwrite=True)
