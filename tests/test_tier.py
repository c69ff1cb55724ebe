"""`curate tier`: quantile boundaries, pooling, the heuristic scorer, the filters and their evidence."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

import data_schemas as ds
from core.config import config_values
from core.models.fake import FakeBackend
from core.rewards import match_iou
from core.workspace import Workspace
from curate.cli import app
from curate.score import ScoreConfig, run_score
from curate.tier import (
    HeuristicWeights,
    TierConfig,
    TierError,
    answer_evidence,
    heuristic_difficulty,
    run_tier,
    spearman,
    tier,
)
from train.losses import group_advantages

runner = CliRunner()
G = 8
GT = [100.0, 100.0, 200.0, 200.0]


# ----------------------------------------------------------------------------------------------
# builders: score rows, sample rows and rollouts written by hand


def sample_row(sid, dataset="coda", rel_size=0.01, occlusion=None, tokens=2, spatial=0, attr=0):
    return dict(
        sample_id=sid,
        dataset=dataset,
        rel_size=rel_size,
        occlusion=occlusion,
        expr_tokens=tokens,
        expr_spatial=spatial,
        expr_attr=attr,
    )


def rollouts_for(sid, ious, boxes=None, lp=-0.2, parsed=None):
    parsed = parsed or [True] * len(ious)
    boxes = boxes or [[GT] if ok else [] for ok in parsed]
    return [
        dict(sample_id=sid, k=k, parsed_ok=ok, boxes=b if ok else [], iou=i if ok else 0.0, mean_logprob=lp)
        for k, (i, b, ok) in enumerate(zip(ious, boxes, parsed, strict=True))
    ]


def frames(
    groups: dict[str, list[dict]], samples: list[dict] | None = None, s_diff=None, alpha=1.0, beta=1.0
):
    """scores, samples and evidence frames from rollouts per sample (S_diff = 1 - mean IoU unless
    given; evidence with the trainer's reward weights alpha, beta)."""
    ro = pl.DataFrame(
        [r for g in groups.values() for r in g],
        schema={
            "sample_id": pl.String,
            "k": pl.Int32,
            "parsed_ok": pl.Boolean,
            "boxes": pl.List(pl.Array(pl.Float64, 4)),
            "iou": pl.Float64,
            "mean_logprob": pl.Float64,
        },
    )
    rows = []
    for sid, g in groups.items():
        ious = np.array([r["iou"] for r in g])
        rows.append(
            dict(
                sample_id=sid,
                iou_mean=ious.mean(),
                iou_var=ious.var(),
                iou_max=ious.max(),
                s_diff=s_diff[sid] if s_diff else 1 - ious.mean(),
            )
        )
    samples = samples or [sample_row(sid) for sid in groups]
    return pl.DataFrame(rows), pl.DataFrame(samples), answer_evidence(ro, alpha, beta)


def mixed(sid, level):
    """A group with signal: IoUs spread around ``level``."""
    return rollouts_for(sid, list(np.clip(level + np.linspace(-0.3, 0.3, G), 0, 1)))


def by_id(result):
    return {r["sample_id"]: r for r in result.table.to_dicts()}


# ----------------------------------------------------------------------------------------------
# tier boundaries


def test_quantile_boundaries_40_30_30_and_ranks_in_difficulty_order():
    groups = {f"s{i}": mixed(f"s{i}", 0.5) for i in range(10)}
    s_diff = {f"s{i}": 0.05 * (9 - i) for i in range(10)}  # s9 easiest ... s0 hardest
    res = tier(*frames(groups, s_diff=s_diff), TierConfig(), "r")
    got = by_id(res)
    assert [got[f"s{i}"]["rank"] for i in range(9, -1, -1)] == list(range(1, 11))
    tiers = [got[f"s{i}"]["tier"] for i in range(9, -1, -1)]
    assert tiers == ["easy"] * 4 + ["medium"] * 3 + ["hard"] * 3
    # other fractions, and the degenerate ones
    res = tier(*frames(groups, s_diff=s_diff), TierConfig(easy=0.2, hard=0.5), "r")
    assert res.table.group_by("tier").len().sort("tier").rows() == [("easy", 2), ("hard", 5), ("medium", 3)]
    res = tier(*frames(groups, s_diff=s_diff), TierConfig(easy=0.0, hard=0.0), "r")
    assert set(res.table["tier"]) == {"medium"}


def test_ties_are_broken_by_sample_id_so_reruns_agree():
    groups = {f"s{i}": mixed(f"s{i}", 0.5) for i in range(5)}
    s_diff = dict.fromkeys(groups, 0.3)
    a = tier(*frames(groups, s_diff=s_diff), TierConfig(), "r").table
    assert a.sort("rank")["sample_id"].to_list() == sorted(groups)
    assert a.sort("rank")["tier"].to_list() == ["easy", "easy", "medium", "hard", "hard"]


def test_per_dataset_versus_pooled_quantiles():
    groups, samples, s_diff = {}, [], {}
    for i in range(10):  # coda is hard overall, bdd100k easy
        for name, base in (("coda", 0.6), ("bdd100k", 0.1)):
            sid = f"{name}{i}"
            groups[sid] = mixed(sid, 0.5)
            samples.append(sample_row(sid, dataset=name))
            s_diff[sid] = base + 0.01 * i
    per = tier(*frames(groups, samples, s_diff), TierConfig(), "r").table
    for name in ("coda", "bdd100k"):
        t = per.filter(pl.col("dataset") == name).group_by("tier").len().sort("tier").rows()
        assert t == [("easy", 4), ("hard", 3), ("medium", 3)]
    assert set(per["pool"]) == {"coda", "bdd100k"}
    pooled = tier(*frames(groups, samples, s_diff), TierConfig(per_dataset=False), "r").table
    assert set(pooled["pool"]) == {"all"}
    # 20 samples: the 8 easiest are bdd100k's, the 6 hardest coda's
    count = pooled.group_by("dataset", "tier").len().sort("dataset", "tier").rows()
    assert count == [
        ("bdd100k", "easy", 8),
        ("bdd100k", "medium", 2),
        ("coda", "hard", 6),
        ("coda", "medium", 4),
    ]
    assert pooled["rank"].sort().to_list() == list(range(1, 21))


def test_quantiles_are_cut_over_kept_rows_and_flagged_rows_get_the_tier_of_their_value():
    groups = {f"k{i}": mixed(f"k{i}", 0.5) for i in range(10)}
    s_diff = {f"k{i}": 0.1 + 0.05 * i for i in range(10)}
    groups["solved"] = rollouts_for("solved", [0.97] * G)  # no signal, easiest
    s_diff["solved"] = 0.01
    groups["hopeless"] = rollouts_for("hopeless", [0.0] * G, lp=-3.0)  # no signal, hardest, unsure
    s_diff["hopeless"] = 0.9
    got = by_id(tier(*frames(groups, s_diff=s_diff), TierConfig(drop_all_wrong=True), "r"))
    kept = [got[f"k{i}"]["tier"] for i in range(10)]
    assert kept == ["easy"] * 4 + ["medium"] * 3 + ["hard"] * 3  # exactly 40/30/30 of the kept
    assert (got["solved"]["tier"], got["solved"]["kept"], got["solved"]["rank"]) == ("easy", False, 1)
    assert (got["hopeless"]["tier"], got["hopeless"]["kept"], got["hopeless"]["rank"]) == ("hard", False, 12)
    # by default the sample no answer gets right stays, the hardest of the kept: 4 easy, 4 medium, 3 hard
    got = by_id(tier(*frames(groups, s_diff=s_diff), TierConfig(), "r"))
    assert (got["hopeless"]["tier"], got["hopeless"]["kept"], got["hopeless"]["filter_reason"]) == (
        "hard",
        True,
        None,
    )
    kept = [got[f"k{i}"]["tier"] for i in range(10)]
    assert kept == ["easy"] * 4 + ["medium"] * 4 + ["hard"] * 2


def test_bad_fractions_and_scorers_are_refused():
    with pytest.raises(TierError, match="easy \\+ hard"):
        TierConfig(easy=0.7, hard=0.5)
    with pytest.raises(TierError, match="--by"):
        TierConfig(by="vibes")


# ----------------------------------------------------------------------------------------------
# filters


def test_all_equal_groups_have_no_signal_and_keep_their_reason():
    groups = {
        "right": rollouts_for("right", [0.95] * G),
        "wrong": rollouts_for("wrong", [0.0] * G, parsed=[False] * G),
        "wrong_parsed": rollouts_for("wrong_parsed", [0.2] * G, lp=-3.0),  # unconfident: not label noise
        "signal": mixed("signal", 0.5),
        "almost_right": rollouts_for("almost_right", [0.95] * 7 + [0.1]),  # one miss: a signal
    }
    got = by_id(tier(*frames(groups), TierConfig(), "r"))
    assert got["right"]["filter_reason"] == "no_signal_right" and not got["right"]["kept"]
    for sid in ("signal", "almost_right", "wrong", "wrong_parsed"):  # all-wrong samples stay by default
        assert got[sid]["kept"] and got[sid]["filter_reason"] is None
    dropped = by_id(tier(*frames(groups), TierConfig(drop_all_wrong=True), "r"))
    assert dropped["wrong"]["filter_reason"] == "no_signal_wrong" and not dropped["wrong"]["kept"]
    assert dropped["wrong_parsed"]["filter_reason"] == "no_signal_wrong"
    assert dropped["signal"]["kept"] and dropped["right"]["filter_reason"] == "no_signal_right"
    # thresholds are parameters: a stricter right_iou frees
    assert by_id(tier(*frames(groups), TierConfig(right_iou=0.99), "r"))["right"]["kept"]


def test_no_signal_means_no_grpo_advantage_under_the_trainers_reward():
    """Issue 14, item 4: an IoU variance under 1e-3 is not "no signal": GRPO divides by the
    group's std, so IoUs of 0.27-0.33 give advantages up to +-1.5, and all-IoU-0 answers of which 2
    of 8 fail the format give +0.54 / -1.62."""
    groups = {
        "close": rollouts_for("close", list(np.linspace(0.27, 0.33, G))),
        "format_split": rollouts_for("format_split", [0.0] * G, parsed=[True] * 6 + [False] * 2, lp=-3.0),
        "tied": rollouts_for("tied", [0.3] * G),
    }
    got = by_id(tier(*frames(groups), TierConfig(), "r"))
    assert got["close"]["kept"] and got["close"]["filter_reason"] is None
    assert got["format_split"]["kept"] and got["format_split"]["filter_reason"] is None
    assert got["format_split"]["reward_std"] == pytest.approx(np.std([1] * 6 + [0] * 2, ddof=1))
    # (all wrong: kept unless --drop-all-wrong, which flags exactly the groups without signal)
    got = by_id(tier(*frames(groups), TierConfig(drop_all_wrong=True), "r"))
    assert got["tied"]["filter_reason"] == "no_signal_wrong" and got["tied"]["reward_std"] == 0.0
    assert got["close"]["filter_reason"] is None and got["format_split"]["filter_reason"] is None
    # the same rule as the trainer's: the flag is exactly "every advantage is 0"
    import torch

    for sid, g in groups.items():
        rewards = torch.tensor([[r["iou"] + float(r["parsed_ok"]) for r in g]], dtype=torch.float32)
        assert bool(group_advantages(rewards)[1][0]) is (got[sid]["filter_reason"] is not None)
    # with the trainer's weights: a run that ignores the format sees no signal in format_split
    no_fmt = by_id(
        tier(*frames(groups, alpha=1.0, beta=0.0), TierConfig(format_weight=0.0, drop_all_wrong=True), "r")
    )
    assert no_fmt["format_split"]["filter_reason"] == "no_signal_wrong"


def test_consistent_confident_misses_are_suspected_label_noise():
    off = [[300.0, 300.0, 380.0, 390.0]]  # every answer points elsewhere: IoU 0 with the annotation
    jitter = [[[300.0 + d, 300.0, 380.0 + d, 390.0]] for d in np.linspace(-2, 2, G)]
    groups = {
        "noisy": rollouts_for("noisy", [0.0] * G, boxes=jitter, lp=-0.1),
        "scattered": rollouts_for(
            "scattered", [0.0] * G, boxes=[[[40.0 * k, 0.0, 40.0 * k + 30, 30.0]] for k in range(G)], lp=-0.1
        ),
        "unsure": rollouts_for("unsure", [0.0] * G, boxes=[off] * G, lp=-2.5),
        "half_parsed": rollouts_for(
            "half_parsed", [0.0] * G, boxes=[off] * G, lp=-0.1, parsed=[True, False] * 4
        ),
    }
    cfg = TierConfig(drop_all_wrong=True)
    got = by_id(tier(*frames(groups), cfg, "r"))
    assert got["noisy"]["filter_reason"] == "label_noise"
    assert got["noisy"]["consensus"] > 0.9 and got["noisy"]["confidence"] > 0.85
    # answers that disagree, or are unsure, or mostly unparsed are "wrong", not evidence against the label
    assert got["scattered"]["filter_reason"] == "no_signal_wrong" and got["scattered"]["consensus"] < 0.1
    assert got["unsure"]["filter_reason"] == "no_signal_wrong"
    assert got["half_parsed"]["filter_reason"] is None  # half the answers fail the format: a signal
    # label noise stays a filter when all-wrong samples are kept (the default)
    default = by_id(tier(*frames(groups), TierConfig(), "r"))
    assert default["noisy"]["filter_reason"] == "label_noise" and not default["noisy"]["kept"]
    assert default["scattered"]["kept"] and default["unsure"]["kept"]
    # without log-probs confidence is unknown: never flagged as label noise
    groups["noisy"] = rollouts_for("noisy", [0.0] * G, boxes=jitter, lp=None)
    got = by_id(tier(*frames(groups), cfg, "r"))
    assert got["noisy"]["confidence"] is None and got["noisy"]["filter_reason"] == "no_signal_wrong"


def test_answer_evidence_by_hand_single_and_multi_box():
    a, b = [0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0]  # IoU 50 / 150 = 1/3
    ro = pl.DataFrame(
        rollouts_for(
            "one", [0.2, 0.4, 0.0], boxes=[[a], [b], []], lp=math.log(0.5), parsed=[True, True, False]
        )
        + rollouts_for("multi", [0.5, 0.5], boxes=[[a, b], [b]])
        + rollouts_for("lonely", [0.9], boxes=[[a]])
    )
    ev = {r["sample_id"]: r for r in answer_evidence(ro).to_dicts()}
    assert math.isclose(ev["one"]["consensus"], 1 / 3)
    assert math.isclose(ev["one"]["confidence"], 0.5) and math.isclose(ev["one"]["parsed_share"], 2 / 3)
    assert ev["one"]["iou_min"] == 0.0
    assert math.isclose(ev["multi"]["consensus"], match_iou(np.array([a, b]), np.array([b])))
    assert ev["lonely"]["consensus"] is None  # one answer: nothing to agree with


# ----------------------------------------------------------------------------------------------
# heuristic scorer and rank agreement


def test_heuristic_difficulty_ranks_size_occlusion_and_wording():
    df = pl.DataFrame(
        [
            sample_row("big_plain", rel_size=0.3, occlusion=0.0, tokens=1),
            sample_row("small_plain", rel_size=0.001, occlusion=0.0, tokens=1),
            sample_row("big_occluded", rel_size=0.3, occlusion=1.0, tokens=1),
            sample_row("big_wordy", rel_size=0.3, occlusion=0.0, tokens=6, spatial=2, attr=1),
            sample_row("small_occluded_wordy", rel_size=0.001, occlusion=1.0, tokens=6, spatial=2, attr=1),
        ]
    ).with_columns(pl.lit("p").alias("pool"))
    h = dict(
        zip(
            df["sample_id"],
            df.select(heuristic_difficulty(df, "pool", HeuristicWeights())).to_series(),
            strict=True,
        )
    )
    assert h["small_occluded_wordy"] == max(h.values()) and h["big_plain"] == min(h.values())
    for harder in ("small_plain", "big_occluded", "big_wordy"):
        assert h[harder] > h["big_plain"]
    assert all(0 <= v <= 1 for v in h.values())
    # weights choose the factors: size only
    size_only = df.select(heuristic_difficulty(df, "pool", HeuristicWeights(1, 0, 0))).to_series().to_list()
    # -rel_size: three ties at ranks 1-3 (average 2), two at 4-5 (4.5); (rank - 1) / (n - 1)
    assert size_only == [0.25, 0.875, 0.25, 0.25, 0.875]
    # unknown occlusion is neutral
    unk = df.with_columns(pl.lit(None, pl.Float64).alias("occlusion"))
    assert set(unk.select(heuristic_difficulty(unk, "pool", HeuristicWeights(0, 1, 0))).to_series()) == {0.5}


def test_spearman():
    assert spearman(np.arange(10.0), np.arange(10.0) ** 3) == pytest.approx(1.0)
    assert spearman(np.arange(10.0), -np.arange(10.0)) == pytest.approx(-1.0)
    assert spearman(np.arange(10.0), np.ones(10)) is None
    assert spearman(np.arange(2.0), np.arange(2.0)) is None


def test_summary_reports_agreement_of_model_and_heuristic_difficulty():
    groups, samples, s_diff = {}, [], {}
    for i in range(12):  # the model finds small objects hard: the two scorers agree
        sid = f"s{i}"
        groups[sid] = mixed(sid, 0.5)
        samples.append(sample_row(sid, rel_size=0.5 / (i + 1)))
        s_diff[sid] = 0.03 * i
    s = tier(*frames(groups, samples, s_diff), TierConfig(heuristic=HeuristicWeights(1, 0, 0)), "r").summary
    assert s["spearman"] == pytest.approx(1.0) and s["spearman_per_dataset"]["coda"] == pytest.approx(1.0)
    assert s["n_in"] == 12 and s["n_kept"] + s["n_flagged"] == s["n_in"]
    h = tier(
        *frames(groups, samples, s_diff), TierConfig(by="heuristic", heuristic=HeuristicWeights(1, 0, 0)), "r"
    )
    m = tier(*frames(groups, samples, s_diff), TierConfig(heuristic=HeuristicWeights(1, 0, 0)), "r")
    assert h.table.sort("sample_id")["tier"].to_list() == m.table.sort("sample_id")["tier"].to_list()


# ----------------------------------------------------------------------------------------------
# on a workspace


_SCORED: dict[str, Workspace] = {}  # one scoring per test process, shared by the test modules


def scored_workspace(src: Workspace, dst, run_id="t") -> Workspace:
    """A private copy of ``src`` with every sample scored by the fake backend (G = 8, run ``run_id``)
    and tiered by model and by heuristic."""
    key = f"{src.root}:{run_id}"
    if key not in _SCORED:
        cache = Workspace(Path(dst).parent / f"scored-{run_id}")
        cache.root.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src.db_path, cache.db_path)
        run_score(cache, ScoreConfig(model="fake", n_samples=G, run_id=run_id), backend=FakeBackend())
        for by in ("model", "heuristic"):
            run_tier(cache, TierConfig(by=by), run_id)
        _SCORED[key] = cache
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy2(_SCORED[key].db_path, dst / "curate.duckdb")
    return Workspace(dst)


@pytest.fixture(scope="module")
def tiered(sample_workspace, tmp_path_factory):
    return scored_workspace(sample_workspace, tmp_path_factory.mktemp("tiered"))


def rows(ws, sql, params=None):
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        return con.execute(sql, params or []).fetchall()
    finally:
        con.close()


def test_run_tier_writes_every_scored_sample_once_per_scorer(tiered):
    (n,) = rows(tiered, "SELECT count(*) FROM scores WHERE run_id = 't'")[0]
    got = dict(
        rows(tiered, "SELECT scorer, count(DISTINCT sample_id) FROM tiers WHERE run_id = 't' GROUP BY 1")
    )
    assert got == {"model": n, "heuristic": n}
    runs = rows(
        tiered,
        "SELECT scorer, n_in, n_kept + n_flagged, spearman IS NOT NULL FROM tier_runs WHERE run_id = 't' ORDER BY 1",
    )
    assert runs == [("heuristic", n, n, True), ("model", n, n, True)]
    # the table matches its schema exactly
    con = duckdb.connect(str(tiered.db_path), read_only=True)
    t = con.sql("SELECT * FROM tiers").to_arrow_table()
    con.close()
    assert ds.conform(t, ds.TIERS).schema.equals(ds.TIERS)
    # the filters fired on the fake model's all-good groups, with their reasons
    reasons = dict(
        rows(tiered, "SELECT filter_reason, count(*) FROM tiers WHERE run_id = 't' AND NOT kept GROUP BY 1")
    )
    assert reasons.get("no_signal_right", 0) > 0 and "no_signal_wrong" not in reasons  # all-wrong stay
    assert rows(tiered, "SELECT count(*) FROM tiers WHERE kept = (filter_reason IS NOT NULL)") == [(0,)]


def test_rerun_changes_nothing_and_new_parameters_replace_only_their_rows(tiered, tmp_path):
    ws = Workspace(tmp_path)
    shutil.copy2(tiered.db_path, tmp_path / "curate.duckdb")
    before = rows(ws, "SELECT * FROM tiers ORDER BY ALL")
    out = run_tier(ws, TierConfig(), None)  # default run: the latest finished one
    assert out.run_id == "t" and not out.changed
    assert rows(ws, "SELECT * FROM tiers ORDER BY ALL") == before
    run_tier(ws, TierConfig(easy=0.2, hard=0.2), "t")
    heur = "SELECT * FROM tiers WHERE run_id = 't' AND scorer = 'heuristic' ORDER BY ALL"
    assert rows(ws, heur) == [r for r in before if r[0] == "t" and r[7] == "heuristic"]
    (easy_share,) = rows(
        ws, "SELECT avg((tier = 'easy')::INT) FROM tiers WHERE run_id = 't' AND scorer = 'model' AND kept"
    )[0]
    assert easy_share == pytest.approx(0.2, abs=0.02)


def test_tier_cli_prints_the_summary_and_fails_in_one_line(tiered, tmp_path):
    res = runner.invoke(app, ["tier", "-w", str(tiered.root)])
    assert res.exit_code == 0, res.output
    assert "Spearman" in res.output and "kept" in res.output and "coda" in res.output
    ws = Workspace(tmp_path / "drop")
    ws.root.mkdir()
    shutil.copy2(tiered.db_path, ws.db_path)
    res = runner.invoke(app, ["tier", "--drop-all-wrong", "-w", str(ws.root)])
    assert res.exit_code == 0, res.output
    (params,) = rows(ws, "SELECT params FROM tier_runs WHERE run_id = 't' AND scorer = 'model'")[0]
    assert config_values(params)["drop_all_wrong"] is True  # the resolved config, as config.toml holds it
    for args, msg in (
        (["--easy", "0.8"], "easy + hard"),
        (["--run-id", "nope"], "no finished score run"),
        (["--by", "magic"], "--by"),
    ):
        res = runner.invoke(app, ["tier", "-w", str(tiered.root), *args])
        assert res.exit_code == 1 and msg in res.output and "Traceback" not in res.output
        assert len(res.output.strip().splitlines()) == 1


def test_tier_before_any_score_run_says_what_to_do(coda_root, tmp_path):
    from conftest import coda_ann, coda_image

    root = coda_root([coda_image(0)], [coda_ann(1, 0, [10, 10, 30, 60])])
    assert (
        runner.invoke(app, ["convert", "coda", "--root", str(root), "-w", str(tmp_path / "ws")]).exit_code
        == 0
    )
    res = runner.invoke(app, ["tier", "-w", str(tmp_path / "ws")])
    assert res.exit_code == 1 and "run `curate score` first" in res.output


def test_an_old_empty_tiers_table_is_brought_to_the_new_schema(tmp_path):
    con = duckdb.connect(str(tmp_path / "curate.duckdb"))
    con.execute("CREATE TABLE tiers (run_id VARCHAR, sample_id VARCHAR, tier VARCHAR)")
    con.close()
    with Workspace(tmp_path).connect() as con:
        cols = [r[0] for r in con.execute("DESCRIBE tiers").fetchall()]
    assert cols == ds.TIERS.names
