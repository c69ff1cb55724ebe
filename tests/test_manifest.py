"""`curate manifest`: stage contents and fractions, the CODA share, m(t), the ablations, the files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from test_tier import scored_workspace
from typer.testing import CliRunner

import data_schemas as ds
from core.plan import (
    Block,
    ManifestConfig,
    ManifestError,
    Plan,
    Stage,
    easy_weight,
    read_plan,
    stage_ranges,
    weights_at,
)
from curate.cli import app
from curate.manifest import build, run_manifest

runner = CliRunner()
TIERS = ("easy", "medium", "hard")


def tier_rows(counts: dict[tuple[str, str], int], split="train", flagged: dict[str, int] | None = None):
    """Rows as ``load_rows`` returns them: per (dataset, split), ``n`` samples tiered 40/30/30."""
    out = []
    for (dataset, sp), n in counts.items():
        n_easy, n_hard = round(0.4 * n), round(0.3 * n)
        for i in range(n):
            tier = "easy" if i < n_easy else "hard" if i >= n - n_hard else "medium"
            out.append(
                dict(
                    sample_id=f"{dataset}/{sp}/{i:04d}",
                    dataset=dataset,
                    split=sp,
                    task="rec",
                    image_path=f"/data/{dataset}/{i}.jpg",
                    width=1280,
                    height=720,
                    prompt_text="the car",
                    category="car",
                    boxes=[[1.0, 2.0, 3.0, 4.0]],
                    tier=tier,
                    s_diff=i / n,
                    kept=True,
                    filter_reason=None,
                    pool=dataset,
                    rank=i + 1,
                )
            )
    for dataset, n in (flagged or {}).items():
        for i in range(n):
            out.append(
                {
                    **out[0],
                    "sample_id": f"{dataset}/flag{i}",
                    "dataset": dataset,
                    "split": split,
                    "kept": False,
                    "filter_reason": "no_signal_right",
                    "tier": "easy",
                }
            )
    return pl.DataFrame(
        out,
        schema_overrides={
            "width": pl.Int32,
            "height": pl.Int32,
            "filter_reason": pl.String,
            "boxes": pl.List(pl.Array(pl.Float64, 4)),
        },
    )


ROWS = {("coda", "val"): 100, ("bdd100k", "train"): 200, ("bdd100k", "val"): 50, ("refcoco", "train"): 40}


def shares(stage_rows: pl.DataFrame, w: np.ndarray) -> dict[str, float]:
    df = stage_rows.select("dataset").with_columns(pl.Series("w", w))
    return {d: round(v, 9) for d, v in df.group_by("dataset").agg(pl.col("w").sum()).iter_rows()}


def tier_share(stage_rows: pl.DataFrame, w: np.ndarray) -> dict[str, float]:
    df = stage_rows.select("tier").with_columns(pl.Series("w", w))
    return {t: round(v, 9) for t, v in df.group_by("tier").agg(pl.col("w").sum()).iter_rows()}


# ----------------------------------------------------------------------------------------------
# the schedule's formulas


def test_easy_weight_m_of_t_at_chosen_steps():
    m = lambda t: easy_weight(t, m0=0.8, w=0.5, T=4000)  # noqa: E731  wT = 2000
    assert m(0) == 0.8
    assert m(1000) == pytest.approx(0.4)
    assert m(1500) == pytest.approx(0.2)
    assert m(2000) == 0.0
    assert m(2001) == 0.0 and m(4000) == 0.0


def test_stage_ranges_with_and_without_the_grounding_stage():
    cfg = ManifestConfig()
    assert stage_ranges(cfg, grounding=True) == [
        (0, 0, 500),
        (1, 500, 2000),
        (2, 2000, 3500),
        (3, 3500, 5000),
    ]
    assert stage_ranges(cfg, grounding=False) == [(1, 0, 1667), (2, 1667, 3333), (3, 3333, 5000)]


def test_bad_parameters_are_refused_in_one_line():
    for kw, msg in (
        ({"schedule": "backwards"}, "--schedule"),
        ({"stages": 0}, "--stages"),
        ({"warmup": 0.0}, "--warmup"),
        ({"grounding_steps": 5000}, "--grounding-steps"),
        ({"primary_share": (0.6, 1.5)}, "--primary-share"),
        ({"m0": 1.2}, "--m0"),
    ):
        with pytest.raises(ManifestError, match=msg):
            ManifestConfig(**kw)


# ----------------------------------------------------------------------------------------------
# the curriculum


def test_curriculum_stages_add_medium_then_hard_and_stage1_draws_the_easiest_40_percent():
    p = build(tier_rows(ROWS), ManifestConfig())
    assert sorted(p.stages) == [0, 1, 2, 3]
    tiers = {k: sorted(set(v["tier"])) for k, v in p.stages.items()}
    assert tiers == {0: list(sorted(TIERS)), 1: ["easy", "medium"], 2: ["easy", "medium"], 3: sorted(TIERS)}
    # of the curriculum data (coda val + bdd100k train: 300 rows) stage 1 holds the easiest 40% and
    # the easier half of medium (for the 1 - m(t) share of its draws), stage 2 all of medium
    n_tier = {k: dict(v.group_by("tier").len().iter_rows()) for k, v in p.stages.items() if k}
    assert n_tier == {
        1: {"easy": 120, "medium": 45},
        2: {"easy": 120, "medium": 90},
        3: {"easy": 120, "medium": 90, "hard": 90},
    }
    medium = p.stages[2].filter(pl.col("tier") == "medium")
    first = set(p.stages[1].filter(pl.col("tier") == "medium")["sample_id"])
    assert medium.filter(pl.col("sample_id").is_in(first))["s_diff"].max() < (
        medium.filter(~pl.col("sample_id").is_in(first))["s_diff"].min()
    )  # the easier half by rank
    assert set(p.stages[1]["sample_id"]) <= set(p.stages[2]["sample_id"])  # cumulative
    # ... and at the first curriculum step every draw is easy (m(0) = m0 = 1): the file's weights
    assert tier_share(p.stages[1], p.stages[1]["weight"].to_numpy()) == {"easy": 1.0, "medium": 0.0}
    assert set(p.stages[0]["dataset"]) == {"refcoco"} and p.stages[0].height == 40
    for k, t in p.stages.items():
        assert t["stage"].unique().to_list() == [k]
        assert t["weight"].sum() == pytest.approx(1.0)
        assert t.columns == ds.MANIFEST.names
    steps = {s.stage: s.steps for s in p.plan.stages}
    assert steps == {0: (0, 500), 1: (500, 2000), 2: (2000, 3500), 3: (3500, 5000)}


def test_splits_train_where_present_else_the_only_one_with_a_note():
    p = build(tier_rows(ROWS), ManifestConfig())
    assert p.plan.splits == {"bdd100k": "train", "coda": "val", "refcoco": "train"}
    assert any("coda: only split 'val'" in n for n in p.plan.notes)
    assert set(p.stages[3].filter(pl.col("dataset") == "bdd100k")["split"]) == {"train"}
    rows = tier_rows({("coda", "val"): 10, ("coda", "test"): 10, ("bdd100k", "train"): 10})
    p = build(rows, ManifestConfig())
    assert "coda" not in p.plan.splits and any("coda: splits test, val" in n for n in p.plan.notes)
    p = build(rows, ManifestConfig(split="val"))
    assert p.plan.splits == {"coda": "val"}


def test_coda_share_moves_from_60_to_80_percent_every_k_steps():
    p = build(tier_rows(ROWS), ManifestConfig())
    cur = [b for b in p.plan.blocks if b.stage > 0]
    assert [b.steps[0] for b in cur] == list(range(500, 5000, 500))
    assert [b.primary_share for b in cur] == pytest.approx(list(np.linspace(0.6, 0.8, 9)))
    s3 = p.stages[3]
    assert shares(s3, weights_at(s3, p.plan, 4999)) == {"coda": 0.8, "bdd100k": 0.2}
    s1 = p.stages[1]
    assert shares(s1, weights_at(s1, p.plan, 500)) == {"coda": 0.6, "bdd100k": 0.4}
    assert shares(s1, s1["weight"].to_numpy()) == {"coda": 0.6, "bdd100k": 0.4}  # the file's weights
    # a block holds its mix for all its steps: recomposition happens only at block starts
    assert np.array_equal(weights_at(s3, p.plan, 4000), weights_at(s3, p.plan, 4499))


def test_the_easy_share_of_the_draws_is_m_of_t_in_every_block():
    cfg = ManifestConfig(m0=1.0, warmup=0.5)  # T = 5000 (the paper's total iterations): wT = 2500
    p = build(tier_rows(ROWS), cfg)
    s1, s2 = p.stages[1], p.stages[2]
    # stage 1, block at step 1500 = curriculum step 1000: m = 1 - 1000 / 2500 = 0.6, in every dataset
    w1 = weights_at(s1, p.plan, 1500)
    assert tier_share(s1, w1) == pytest.approx({"easy": 0.6, "medium": 0.4})
    coda1 = (s1["dataset"] == "coda").to_numpy()
    assert tier_share(s1.filter(coda1), w1[coda1] / w1[coda1].sum()) == pytest.approx(
        {"easy": 0.6, "medium": 0.4}
    )
    assert np.allclose(w1[coda1 & (s1["tier"] == "easy").to_numpy()], 0.65 * 0.6 / 40)  # even within a kind
    # stage 2 starts at step 2000 = curriculum step 1500: m = 1 - 1500 / 2500 = 0.4
    blk = next(b for b in p.plan.blocks if b.steps[0] == 2000)
    assert blk.m == pytest.approx(0.4) and blk.easy_share == pytest.approx(0.4)
    assert tier_share(s2, weights_at(s2, p.plan, 2000)) == pytest.approx({"easy": 0.4, "medium": 0.6})
    # the dataset mix is untouched by it
    assert shares(s2, weights_at(s2, p.plan, 2000)) == pytest.approx({"coda": 0.675, "bdd100k": 0.325})
    # from w*T on the easy rows get no draws; medium and hard share the rest by rows
    s3 = p.stages[3]
    w = weights_at(s3, p.plan, 4000)
    assert tier_share(s3, w) == pytest.approx({"easy": 0.0, "medium": 0.5, "hard": 0.5})


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"stages": 5},
        {"stages": 2, "recompose_every": 300},
        {"m0": 0.7, "warmup": 0.3},
        {"grounding_steps": 0},
    ],
)
def test_the_easy_share_falls_block_by_block_without_a_cliff_and_is_0_after_wT(kw):
    cfg = ManifestConfig(**kw)
    p = build(tier_rows(ROWS), cfg)
    g = p.plan.curriculum_start
    wT = cfg.warmup * cfg.total_steps
    slope_per_block = cfg.m0 * cfg.recompose_every / wT
    easy = []
    for blk in (b for b in p.plan.blocks if b.stage > 0):
        a = blk.steps[0]
        rows = p.stages[blk.stage]
        share = tier_share(rows, weights_at(rows, p.plan, a)).get("easy", 0.0)
        assert share == pytest.approx(easy_weight(a - g, cfg.m0, cfg.warmup, cfg.total_steps), abs=1e-9)
        easy.append((a, share))
    assert easy[0] == (g, pytest.approx(cfg.m0))  # m0 at the first curriculum step
    for (_, before), (_, after) in zip(easy, easy[1:], strict=False):
        assert 0 <= before - after <= slope_per_block + 1e-9  # stage starts included
    assert all(share == 0.0 for a, share in easy if a - g >= wT)


def test_a_kind_a_stage_lacks_gives_its_share_of_the_draws_to_the_other():
    # no easy rows at all: at m = 1 the medium rows still take every draw (no stage without draws)
    p = build(tier_rows(ROWS).filter(pl.col("tier") != "easy"), ManifestConfig())
    s1 = p.stages[1]
    assert tier_share(s1, weights_at(s1, p.plan, 500)) == {"medium": 1.0}
    assert "stage 1 holds no easy rows: its other rows take the share m(t) too" in p.plan.notes
    # CODA holds only easy rows: the easy share stays m, BDD100K takes every harder draw
    rows = tier_rows(ROWS).filter((pl.col("dataset") != "coda") | (pl.col("tier") == "easy"))
    p = build(rows, ManifestConfig())
    s2 = p.stages[2]
    w = weights_at(s2, p.plan, 2000)  # m = 0.4, CODA's share 0.675
    assert tier_share(s2, w) == pytest.approx({"easy": 0.4, "medium": 0.6})
    assert shares(s2, w) == pytest.approx({"coda": 0.4 * 0.675, "bdd100k": 0.4 * 0.325 + 0.6})
    # after w T CODA has nothing to draw: its share goes to BDD100K (and the plan says so)
    blk = next(b for b in p.plan.blocks if b.steps[0] == 4000)
    assert blk.dataset_share == {"bdd100k": 1.0, "coda": 0.0}
    s3 = p.stages[3]
    assert shares(s3, weights_at(s3, p.plan, 4000)) == {"bdd100k": 1.0, "coda": 0.0}


def test_more_stages_cut_the_medium_tier_into_slices():
    p = build(tier_rows(ROWS), ManifestConfig(stages=5))
    n = {k: v.height for k, v in p.stages.items() if k}
    assert n[1] > 120 and n[5] == 300 and n[1] < n[2] < n[3] < n[4] < n[5]
    assert set(p.stages[4]["tier"]) == {"easy", "medium"} and set(p.stages[5]["tier"]) == set(TIERS)
    assert p.stages[4].filter(pl.col("tier") == "medium").height == 90  # all of medium before hard


def test_flagged_rows_stay_out_unless_asked_and_are_counted():
    rows = tier_rows(ROWS, flagged={"coda": 7})
    p = build(rows, ManifestConfig())
    assert p.plan.filtered_out == {"no_signal_right": 7}
    assert not p.stages[3]["sample_id"].str.contains("flag").any()
    p = build(rows, ManifestConfig(include_filtered=True))
    assert p.stages[3]["sample_id"].str.contains("flag").sum() == 7


def test_no_grounding_rows_gives_the_curriculum_every_step():
    p = build(tier_rows({("coda", "val"): 50, ("bdd100k", "train"): 50}), ManifestConfig())
    assert 0 not in p.stages and p.plan.stages[0].steps == (0, 1667)
    assert any("stage 0 dropped" in n for n in p.plan.notes)


# ----------------------------------------------------------------------------------------------
# the ablations


@pytest.mark.parametrize(
    "schedule, tiers",
    [("random", set(TIERS)), ("full", set(TIERS)), ("easy-only", {"easy"}), ("hard-only", {"hard"})],
)
def test_ablation_schedules_write_the_same_files(schedule, tiers):
    p = build(tier_rows(ROWS), ManifestConfig(schedule=schedule))
    assert sorted(p.stages) == [0, 1, 2, 3]
    expect = {"easy": 120, "medium": 90, "hard": 90}
    for k in (1, 2, 3):
        t = p.stages[k]
        assert set(t["tier"]) == tiers and t.height == sum(expect[x] for x in tiers)
        assert t["weight"].sum() == pytest.approx(1.0)
    s1 = p.stages[1]
    w = s1["weight"].to_numpy()
    if schedule == "random":  # uniform over rows: no dataset mix, no difficulty weighting
        assert np.allclose(w, 1 / s1.height)
        assert shares(s1, weights_at(s1, p.plan, 4999)) == shares(s1, w)
    else:
        assert shares(s1, w) == {"coda": 0.6, "bdd100k": 0.4}
        assert tier_share(s1, weights_at(s1, p.plan, 4999)) == tier_share(s1, w) or schedule != "full"
    assert p.plan.schedule == schedule and p.plan.params.schedule == schedule


def test_full_schedule_never_down_weights_easy_rows():
    p = build(tier_rows(ROWS), ManifestConfig(schedule="full"))
    s = p.stages[3]
    w = weights_at(s, p.plan, 4999)
    coda = (s["dataset"] == "coda").to_numpy()
    assert np.allclose(w[coda], 0.8 / coda.sum())  # uniform within the dataset, whatever the tier


# ----------------------------------------------------------------------------------------------
# plan.json: one writer, one reader


def test_plan_json_reads_back_to_the_same_plan_and_the_same_text(tmp_path):
    p = build(tier_rows(ROWS, flagged={"coda": 3}), ManifestConfig(), {"score_runs": [{"run_id": "t"}]})
    plan = Plan.from_json(p.plan.to_json())
    assert plan == p.plan and plan.to_json() == p.plan.to_json()
    (tmp_path / "plan.json").write_text(p.plan.to_json())
    assert read_plan(tmp_path / "plan.json") == p.plan
    assert isinstance(plan.stages[1], Stage) and isinstance(plan.blocks[-1], Block)
    assert plan.params == ManifestConfig() and plan.stage(3).tiers == ("easy", "medium", "hard")


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d.pop("schedule"), "plan key schedule is missing"),
        (lambda d: d.update(total_steps="many"), "plan key total_steps is"),
        (
            lambda d: d["stages"][1].update(steps=[5]),
            "plan key stages[1].steps is [5], expected [start, end]",
        ),
        (lambda d: d["stages"][0].pop("file"), "plan key stages[0].file is missing"),
        (lambda d: d["blocks"][2]["dataset_share"].update(coda="lots"), "plan key blocks[2].dataset_share"),
        (lambda d: d["params"].update(sideways=1), "plan key params.sideways is not a `curate manifest`"),
        (lambda d: d["params"].update(stages=0), "plan key params holds bad parameters (--stages 0"),
        (lambda d: d.update(notes="one"), "plan key notes is"),
    ],
)
def test_a_bad_plan_key_is_named_in_one_line(tmp_path, edit, key):
    data = json.loads(build(tier_rows(ROWS), ManifestConfig()).plan.to_json())
    edit(data)
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ManifestError) as e:
        read_plan(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and key in msg and "\n" not in msg, msg


# ----------------------------------------------------------------------------------------------
# on a workspace


@pytest.fixture(scope="module")
def tiered(sample_workspace, tmp_path_factory):
    return scored_workspace(sample_workspace, tmp_path_factory.mktemp("manifest_ws"))


def test_files_plan_and_idempotent_rerun(tiered):
    out = run_manifest(tiered, ManifestConfig(run_ids=("t",)))
    mdir = tiered.root / "manifests"
    names = sorted(p.name for p in mdir.iterdir())
    assert names == ["plan.json", "stage0.parquet", "stage1.parquet", "stage2.parquet", "stage3.parquet"]
    plan = json.loads((mdir / "plan.json").read_text())
    assert [r["run_id"] for r in plan["source"]["score_runs"]] == ["t"]
    assert [(r["run_id"], r["scorer"]) for r in plan["source"]["tier_runs"]] == [("t", "model")]
    assert plan["params"] == ManifestConfig(run_ids=("t",)).as_dict() and plan["params"]["run_ids"] == ["t"]
    for st in plan["stages"]:
        path = mdir / st["file"]
        assert pq.read_schema(path).equals(ds.MANIFEST, check_metadata=True)
        t = pl.read_parquet(path)
        assert t.height == st["rows"] > 0 and t["weight"].sum() == pytest.approx(1.0)
        # rows are self-contained: the image is where the row says
        assert all(Path(p).is_absolute() and os.path.exists(p) for p in t["image_path"].unique().to_list())
    assert set(pl.read_parquet(mdir / "stage0.parquet")["dataset"]) <= {"refcoco", "refcoco+", "refcocog"}
    assert set(pl.read_parquet(mdir / "stage3.parquet")["dataset"]) == {"coda", "bdd100k"}
    mtimes = {p.name: p.stat().st_mtime_ns for p in mdir.iterdir()}
    again = run_manifest(tiered, ManifestConfig(run_ids=("t",)))
    assert again.changed == [] and {p.name: p.stat().st_mtime_ns for p in mdir.iterdir()} == mtimes
    assert out.plan.created_at == again.plan.created_at
    # a shorter plan removes the stage files it no longer has
    fewer = run_manifest(tiered, ManifestConfig(run_ids=("t",), stages=2))
    assert "-stage3.parquet" in fewer.changed and not (mdir / "stage3.parquet").exists()


def test_manifest_cli_summary_and_errors(tiered, tmp_path):
    res = runner.invoke(app, ["manifest", "-w", str(tiered.root), "--run-id", "t", "--schedule", "easy-only"])
    assert res.exit_code == 0, res.output
    assert "stage1.parquet" in res.output and "score runs: t (" in res.output
    for args, msg in (
        (["--schedule", "sideways"], "--schedule"),
        (["--primary-share", "lots"], "--primary-share"),
        (["--run-id", "nope"], "no finished score run"),
        (["--by", "heuristic", "--run-id", "t", "--grounding-steps", "6000"], "--grounding-steps"),
    ):
        res = runner.invoke(app, ["manifest", "-w", str(tiered.root), *args])
        assert res.exit_code == 1 and msg in res.output and "Traceback" not in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1


def test_several_score_runs_build_one_plan_and_the_latest_run_wins(tiered, tmp_path):
    import shutil

    import duckdb

    from core.models.fake import FakeBackend
    from core.workspace import Workspace
    from curate.score import ScoreConfig, run_score
    from curate.tier import TierConfig, run_tier

    ws = Workspace(tmp_path)
    shutil.copy2(tiered.db_path, tmp_path / "curate.duckdb")
    run_score(
        ws, ScoreConfig(model="fake", n_samples=4, dataset="coda", run_id="u"), backend=FakeBackend(seed=1)
    )
    with pytest.raises(ManifestError, match="curate tier --run-id u"):
        run_manifest(ws, ManifestConfig(run_ids=("t", "u")))
    run_tier(ws, TierConfig(), "u")
    out = run_manifest(ws, ManifestConfig(run_ids=("t", "u")))
    assert [r["run_id"] for r in out.plan.source["score_runs"]] == ["t", "u"]
    s3 = pl.read_parquet(out.out_dir / "stage3.parquet")
    con = duckdb.connect(str(ws.db_path), read_only=True)
    want = dict(con.execute("SELECT sample_id, s_diff FROM scores WHERE run_id = 'u'").fetchall())
    con.close()
    coda = s3.filter(pl.col("dataset") == "coda")
    assert coda.height > 0 and all(want[i] == d for i, d in coda.select("sample_id", "s_diff").iter_rows())
    assert s3["sample_id"].is_unique().all()
