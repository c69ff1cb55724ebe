"""`curate score`: difficulty formulas, durable parts, skips, sharding (crashes, kills and locking:
tests/reliability/test_crashes.py)."""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import data_schemas as ds
from core.config import config_dict, config_toml, config_values, load_config
from core.difficulty import DIFFICULTIES, DifficultyWeights, s_diff_frame
from core.models.fake import FakeBackend
from core.rewards import label_agrees
from core.workspace import Workspace
from curate.cli import app
from curate.score import Run, ScoreConfig, ScoreError, run_score
from curate.tier import TierConfig, run_tier

REPO = Path(__file__).resolve().parents[1]
CURATE = str(REPO / ".venv" / "bin" / "curate")


def rows(sample_id, ious, ok, agree, lps):
    return [
        dict(sample_id=sample_id, k=k, iou=i, parsed_ok=o, label_ok=a, mean_logprob=lp)
        for k, (i, o, a, lp) in enumerate(zip(ious, ok, agree, lps, strict=True))
    ]


def test_difficulty_formulas_by_hand():
    df = pl.DataFrame(
        rows(
            "a",
            [1.0, 1.0, 0.0, 0.0],
            [True, True, True, False],
            [True, True, False, False],
            [0.0, 0.0, math.log(0.5), None],
        )
        + rows("b", [0.8] * 4, [True] * 4, [True] * 4, [None] * 4)
        + rows("c", [0.5] * 4, [True, True, True, False], [True, True, False, False], [0.0] * 4)
    )
    out = {r["sample_id"]: r for r in s_diff_frame(df).to_dicts()}
    a = out["a"]
    assert a["iou_mean"] == 0.5 and a["iou_var"] == 0.25 and a["iou_max"] == 1.0
    assert a["format_rate"] == 0.75
    # p_k = exp(lp): 1, 1, 0.5, 1 (missing log-prob counts as 1); good answers are the first two
    assert math.isclose(a["p_sem"], (1 + 1 + 0 + 0) / 4)
    # miss = 1 - 0.5 + 0.5 * 0.25; S_diff = (0.75 miss + 0.25 (1 - P_sem)) / (0.75 + 0.25)
    assert math.isclose(a["s_diff"], 0.75 * 0.625 + 0.25 * 0.5)
    b = out["b"]
    assert b["iou_var"] == 0.0 and b["p_sem"] == 1.0
    assert math.isclose(b["s_diff"], 0.75 * 0.2)
    # c: a's mean IoU and P_sem, answers that agree: easier than a
    assert out["c"]["p_sem"] == a["p_sem"] and out["c"]["iou_var"] == 0.0
    assert math.isclose(out["c"]["s_diff"], 0.75 * 0.5 + 0.25 * 0.5) and out["c"]["s_diff"] < a["s_diff"]
    # other weights: IoU only, and the variance's coefficient
    w = DifficultyWeights(w_iou=1.0, w_var=0.0, w_sem=0.0)
    s = {r["sample_id"]: r["s_diff"] for r in s_diff_frame(df, w).to_dicts()}
    assert s == {"a": 0.5, "b": pytest.approx(0.2), "c": 0.5}


def s_diff_of(ious, p=0.5):
    """S_diff of one sample whose answers are all valid and agreeing, at probability p each."""
    df = pl.DataFrame(
        rows("s", list(ious), [True] * len(ious), [True] * len(ious), [math.log(p)] * len(ious))
    )
    return s_diff_frame(df)["s_diff"].item()


def test_more_right_answers_always_make_a_sample_easier():
    """k of 8 answers at IoU 1, the rest at 0 (issue 14, item 1): the old sum gave 0.500, 0.547,
    0.5625, 0.547, 0.500, ... for k = 0, 1, 2, 3, 4: one right answer ranked harder than none."""
    s = [s_diff_of([1.0] * k + [0.0] * (8 - k)) for k in range(9)]
    assert (np.diff(s) < 0).all(), s


iou_lists = st.lists(st.floats(0.0, 1.0), min_size=2, max_size=8)


@settings(max_examples=300, deadline=None)
@given(iou_lists, st.integers(0, 7), st.floats(0.0, 1.0), st.floats(0.01, 1.0))
def test_raising_any_answers_iou_never_makes_a_sample_harder(ious, j, to, p):
    j %= len(ious)
    raised = list(ious)
    raised[j] = max(ious[j], to)
    before, after = s_diff_of(ious, p), s_diff_of(raised, p)
    assert after <= before + 1e-12
    if raised[j] > ious[j] + 1e-6:
        assert after < before


@settings(max_examples=300, deadline=None)
@given(iou_lists, st.floats(0.0, 0.9), st.floats(0.01, 1.0))
def test_at_equal_mean_iou_more_disagreement_is_harder(ious, c, p):
    """Pulling every answer towards the mean by c keeps the mean and lowers the variance."""
    m = float(np.mean(ious))
    tighter = [m + c * (x - m) for x in ious]
    if np.var(ious) - np.var(tighter) > 1e-9:
        assert s_diff_of(ious, p) > s_diff_of(tighter, p)
    else:
        assert s_diff_of(ious, p) == pytest.approx(s_diff_of(tighter, p))


def test_weights_that_would_break_the_ordering_are_refused(fresh_workspace):
    with pytest.raises(ValueError, match="w_var"):
        DifficultyWeights(w_var=0.6)
    with pytest.raises(ValueError, match="w_iou"):
        DifficultyWeights(w_iou=0.0, w_sem=0.0)
    res = CliRunner().invoke(
        app, ["score", "--model", "fake", "--w-var", "0.7", "-w", str(fresh_workspace.root)]
    )
    assert res.exit_code == 1 and "w_var" in res.output and len(res.output.strip().splitlines()) == 1


def test_p_sem_carries_the_models_confidence():
    """Eight valid answers at p = 0.9 and at p = 0.007 are not equally plausible (issue 14, item 2)."""
    sure = rows("sure", [0.8] * 8, [True] * 8, [True] * 8, [math.log(0.9)] * 8)
    unsure = rows("unsure", [0.8] * 8, [True] * 8, [True] * 8, [math.log(0.007)] * 8)
    out = {r["sample_id"]: r for r in s_diff_frame(pl.DataFrame(sure + unsure)).to_dicts()}
    assert math.isclose(out["sure"]["p_sem"], 0.9) and math.isclose(out["unsure"]["p_sem"], 0.007)
    assert out["unsure"]["s_diff"] > out["sure"]["s_diff"]


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.booleans(), st.booleans(), st.floats(-6.0, 0.0)), min_size=1, max_size=8),
    st.floats(0.01, 0.99),
)
def test_scaling_every_answer_probability_down_lowers_p_sem(answers, scale):
    ok = [o for o, _, _ in answers]
    agree = [o and a for o, a, _ in answers]
    lps = [lp for _, _, lp in answers]

    def p_sem(lp):
        df = pl.DataFrame(rows("s", [0.5] * len(ok), ok, agree, lp))
        return s_diff_frame(df)["p_sem"].item()

    before, after = p_sem(lps), p_sem([lp + math.log(scale) for lp in lps])
    if any(agree):
        assert after < before
        assert math.isclose(after, scale * before, rel_tol=1e-9)
    else:
        assert after == before == 0.0


def test_difficulty_functions_by_hand():
    df = pl.DataFrame(rows("a", [1.0, 0.6, 0.4, 0.0], [True] * 4, [True] * 4, [0.0] * 4))
    got = {name: s_diff_frame(df, difficulty=name)["s_diff"].item() for name in DIFFICULTIES}
    assert got["pass-rate"] == 0.5  # two of four answers at IoU >= 0.5
    assert got["mean-iou"] == 0.5
    assert got["paper"] == pytest.approx(0.75 * (1 - 0.5 + 0.5 * 0.13))  # P_sem 1
    with pytest.raises(ValueError, match="pass-rate"):
        s_diff_frame(df, difficulty="vibes")
    with pytest.raises(ValueError, match="--difficulty"):
        ScoreConfig(difficulty="vibes")


def test_each_run_records_its_difficulty_function_and_formula(fresh_workspace):
    ws = fresh_workspace
    cfg = dict(model="fake", n_samples=4, dataset="cctsdb")
    paper = run_score(ws, ScoreConfig(**cfg), backend=FakeBackend())
    passes = run_score(ws, ScoreConfig(**cfg, difficulty="pass-rate"), backend=FakeBackend())
    assert paper.run_id != passes.run_id  # a variant is its own run (the same answers: same seed)
    recorded = {
        r[0]: (r[1], json.loads(r[2])["s_diff"])
        for r in db_rows(ws, "SELECT run_id, difficulty, formulas FROM score_runs")
    }
    assert recorded[paper.run_id] == ("paper", DIFFICULTIES["paper"].formula)
    assert recorded[passes.run_id] == ("pass-rate", "1 - mean_k [iou_k >= 0.5]")
    (bad,) = db_rows(
        ws,
        "SELECT count(*) FROM scores s JOIN (SELECT run_id, sample_id, avg((iou >= 0.5)::INT) AS passed "
        "FROM rollouts GROUP BY ALL) r USING (run_id, sample_id) "
        f"WHERE run_id = '{passes.run_id}' AND abs(s.s_diff - (1 - r.passed)) > 1e-12",
    )[0]
    assert bad == 0

    for by in ("model", "heuristic"):
        run_tier(ws, TierConfig(by=by), passes.run_id)
    tiered = db_rows(
        ws, f"SELECT scorer, difficulty, formula FROM tier_runs WHERE run_id = '{passes.run_id}'"
    )
    assert sorted(tiered)[1] == ("model", "pass-rate", "1 - mean_k [iou_k >= 0.5]")
    assert sorted(tiered)[0][:2] == ("heuristic", "pass-rate") and "rel_size" in sorted(tiered)[0][2]
    res = CliRunner().invoke(app, ["score", "--model", "fake", "--difficulty", "vibes", "-w", str(ws.root)])
    assert res.exit_code == 1 and "pass-rate" in res.output and len(res.output.strip().splitlines()) == 1


def test_a_database_of_an_older_version_gets_the_new_columns(tmp_path):
    con = duckdb.connect(str(tmp_path / "curate.duckdb"))
    ddl = ds.duckdb_ddl("score_runs")
    con.execute(ddl[: ddl.index(',\n  "difficulty"')] + "\n)")  # score_runs as it was, up to formulas
    old = [r[0] for r in con.execute("DESCRIBE score_runs").fetchall()]
    assert old == ds.SCORE_RUNS.names[: ds.SCORE_RUNS.names.index("formulas") + 1]
    con.execute(
        "INSERT INTO score_runs VALUES ('old', 'm', 'fp', 'v1', 8, 1.0, 1.0, 0, now(), now(), 3, '{}')"
    )
    con.close()
    with Workspace(tmp_path).connect() as con:
        assert [r[0] for r in con.execute("DESCRIBE score_runs").fetchall()] == ds.SCORE_RUNS.names
        assert con.execute("SELECT run_id, difficulty FROM score_runs").fetchall() == [("old", None)]


class CutFake(FakeBackend):
    """The fake model, its answers cut (unfinished) where longer than the decoding limit."""

    def sample(self, requests, n_samples, gen):
        from dataclasses import replace

        self.limits = [*getattr(self, "limits", []), gen.max_new_tokens]
        groups = super().sample(requests, n_samples, gen)
        return [[replace(c, finished=len(c.token_ids) < gen.max_new_tokens) for c in g] for g in groups]


def test_each_run_records_its_share_of_answers_cut_at_the_token_budget(fresh_workspace):
    """Issue 14, item 7: answers get a budget from their targets (none of the fake's is cut), and
    the share cut is kept per answer and per run."""
    ws = fresh_workspace
    cfg = dict(model="fake", n_samples=4, dataset="bdd100k")
    auto, fixed = CutFake(), CutFake()
    a = run_score(ws, ScoreConfig(**cfg, run_id="auto"), backend=auto)
    f = run_score(ws, ScoreConfig(**cfg, run_id="fixed", max_new_tokens=40), backend=fixed)
    shares = dict(db_rows(ws, "SELECT run_id, truncated_share FROM score_runs"))
    assert shares["auto"] == 0.0 and shares["fixed"] > 0.5
    assert a.summary["truncated_share"] == 0.0 and f.summary["truncated_share"] == shares["fixed"]
    assert set(fixed.limits) == {40} and min(auto.limits) > 40 and len(set(auto.limits)) > 1
    (n_cut,) = db_rows(ws, "SELECT count(*) FILTER (truncated) FROM rollouts WHERE run_id = 'fixed'")[0]
    assert n_cut == round(shares["fixed"] * 4 * f.n_scored)
    (budget,) = db_rows(ws, "SELECT formulas FROM score_runs WHERE run_id = 'auto'")[0]
    assert "ceil" in json.loads(budget)["token_budget"]


def test_a_part_written_before_truncation_was_kept_still_folds(fresh_workspace):
    import pyarrow.parquet as pq

    ws = fresh_workspace
    cfg = ScoreConfig(model="fake", n_samples=2, dataset="cctsdb", run_id="old")
    run_score(ws, cfg, backend=FakeBackend())
    for p in Run(ws, "old").dir.glob("part-*.parquet"):
        pq.write_table(pq.read_table(p).drop_columns(["truncated"]), p)
    con = duckdb.connect(str(ws.db_path))
    con.execute("DELETE FROM score_runs WHERE run_id = 'old'")
    con.close()
    out = run_score(ws, cfg, backend=FakeBackend())
    assert out.n_scored > 0 and out.summary["truncated_share"] is None
    assert db_rows(ws, "SELECT truncated_share FROM score_runs WHERE run_id = 'old'") == [(None,)]


@pytest.mark.parametrize(
    "label, category, prompt, ok",
    [
        (None, "car", "the car", True),
        ("Car", "car", "the car", True),
        ("traffic_light", "traffic light", "x", True),
        ("the red car on the left", "car", "the red car on the left", True),
        ("pedestrian", "car", "the car", False),
    ],
)
def test_label_agreement(label, category, prompt, ok):
    assert label_agrees(label, category, prompt) is ok


CFG = ScoreConfig(model="fake", n_samples=4, dataset="coda", part_size=16, run_id="t")


def db_rows(ws, sql):
    con = duckdb.connect(str(ws.db_path), read_only=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def test_scores_every_sample_exactly_once_and_rerun_does_nothing(fresh_workspace):
    ws = fresh_workspace
    out = run_score(ws, CFG, backend=FakeBackend())
    (n_samples,) = db_rows(ws, "SELECT count(*) FROM samples WHERE dataset = 'coda'")[0]
    assert out.n_scored == n_samples and not out.already_finished
    assert db_rows(ws, "SELECT count(*), count(DISTINCT sample_id) FROM scores WHERE run_id = 't'") == [
        (n_samples, n_samples)
    ]
    assert db_rows(ws, "SELECT count(*) FROM rollouts WHERE run_id = 't'")[0][0] == 4 * n_samples
    assert db_rows(
        ws, "SELECT min(s_diff) >= 0, max(s_diff) <= 1, avg(format_rate) < 1 FROM scores WHERE run_id = 't'"
    ) == [(True, True, True)]
    (run,) = db_rows(ws, "SELECT n_samples, n_scored, formulas FROM score_runs WHERE run_id = 't'")
    assert run[0] == 4 and run[1] == n_samples and "w_iou" in run[2]
    for p in Run(ws, "t").dir.glob("part-*.parquet"):
        assert (
            __import__("pyarrow.parquet").parquet.read_schema(p).equals(ds.ROLLOUT_PARTS, check_metadata=True)
        )
    again = run_score(ws, CFG, backend=FakeBackend())
    assert again.already_finished


def test_a_run_keeps_its_resolved_config_as_config_toml_beside_run_json(fresh_workspace):
    ws = fresh_workspace
    cfg = ScoreConfig(model="fake", n_samples=4, dataset="cctsdb", run_id="c", weights=DifficultyWeights(0.5))
    run_score(ws, cfg, backend=FakeBackend())
    run = Run(ws, "c")
    assert load_config(ScoreConfig, run.dir / "config.toml") == cfg  # written by core.config, read back
    meta = json.loads((run.dir / "run.json").read_text())
    assert "config" not in meta and meta["model_fingerprint"] == FakeBackend().fingerprint
    assert "w_iou" in json.dumps(meta["formulas"])


def test_the_resolved_config_text_reads_back_nested_tables_and_odd_values_included(tmp_path):
    cfg = ScoreConfig(model='a "quoted" \\path é😀', weights=DifficultyWeights(0.5, 0.25, 0.5), limit=3)
    text = config_toml(cfg, "a header")
    assert text.startswith("# a header\n") and "\n[weights]\nw_iou = 0.5\n" in text and "dataset" not in text
    (tmp_path / "config.toml").write_text(text)
    assert load_config(ScoreConfig, tmp_path / "config.toml") == cfg
    assert config_values(text) == {k: v for k, v in config_dict(cfg).items() if v is not None}
    assert config_values(json.dumps({"easy": 0.4})) == {"easy": 0.4}  # a row stored before: JSON
    (tmp_path / "bad.toml").write_text("[weights]\nw_vibes = 1.0\n")
    with pytest.raises(ValueError, match="unknown config keys weights.w_vibes"):
        load_config(ScoreConfig, tmp_path / "bad.toml")


def test_a_run_started_before_config_toml_resumes_from_its_run_json(fresh_workspace):
    ws = fresh_workspace
    cfg = ScoreConfig(model="fake", n_samples=4, dataset="cctsdb", run_id="old", engine="vllm")
    run = Run(ws, "old")
    run.dir.mkdir(parents=True)
    meta = {"run_id": "old", "config": config_dict(cfg), "model": "fake", "formulas": {}}
    meta |= {"model_fingerprint": "f", "prompt_version": "p", "started_at": "2026-01-01T00:00:00"}
    (run.dir / "run.json").write_text(json.dumps(meta))  # the older layout: the config inside run.json
    with pytest.raises(ScoreError, match="--engine vllm"):
        run_score(
            ws, ScoreConfig(model="fake", n_samples=4, dataset="cctsdb", run_id="old"), backend=FakeBackend()
        )


def test_missing_images_and_empty_prompts_are_skipped_with_a_reason(fresh_workspace):
    ws = fresh_workspace
    con = duckdb.connect(str(ws.db_path))
    sid = con.execute(
        "SELECT sample_id FROM samples WHERE dataset = 'cctsdb' ORDER BY sample_id LIMIT 1"
    ).fetchone()[0]
    img = con.execute("SELECT image_id FROM samples WHERE sample_id = ?", [sid]).fetchone()[0]
    con.execute("UPDATE images SET file_name = 'gone.png' WHERE image_id = ?", [img])
    con.execute(
        "UPDATE samples SET prompt_text = ' ' WHERE sample_id = (SELECT max(sample_id) FROM samples WHERE dataset = 'cctsdb')"
    )
    con.close()
    out = run_score(
        ws, ScoreConfig(model="fake", n_samples=2, dataset="cctsdb", run_id="s"), backend=FakeBackend()
    )
    reasons = dict(db_rows(ws, "SELECT reason, count(*) FROM score_skips WHERE run_id = 's' GROUP BY 1"))
    assert reasons["empty_prompt"] == 1 and reasons["missing_image"] >= 1
    assert out.n_skipped == sum(reasons.values())
    (n,) = db_rows(ws, "SELECT count(*) FROM samples WHERE dataset = 'cctsdb'")[0]
    assert out.n_scored + out.n_skipped == n  # in = scored + skipped


def test_garbage_answers_are_format_failures_not_crashes(fresh_workspace):
    garbage = FakeBackend(mix=(0.0, 0.0, 1.0), spread=0.0)
    run_score(
        fresh_workspace, ScoreConfig(model="fake", n_samples=3, dataset="cctsdb", run_id="g"), backend=garbage
    )
    # every answer wrong: no IoU, no spread, no plausibility -> S_diff = (0.75 * 1 + 0.25 * 1) / 1
    assert db_rows(
        fresh_workspace, "SELECT max(format_rate), max(iou_mean), min(s_diff) FROM scores WHERE run_id = 'g'"
    ) == [(0.0, 0.0, 1.0)]


@pytest.mark.slow
def test_two_process_sharded_scoring(fresh_workspace):
    ws = fresh_workspace
    torchrun = str(REPO / ".venv" / "bin" / "torchrun")
    cmd = [
        torchrun,
        "--nproc_per_node",
        "2",
        "--master_port",
        str(29500 + os.getpid() % 1000),
        CURATE,
        "score",
        "--model",
        "fake",
        "--samples",
        "4",
        "--part-size",
        "8",
        "--dataset",
        "coda",
        "--run-id",
        "dist",
        "-w",
        str(ws.root),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    (n,) = db_rows(ws, "SELECT count(*) FROM samples WHERE dataset = 'coda'")[0]
    assert db_rows(ws, "SELECT count(*), count(DISTINCT sample_id) FROM scores WHERE run_id = 'dist'") == [
        (n, n)
    ]
    assert np.isclose(db_rows(ws, "SELECT count(*) FROM rollouts WHERE run_id = 'dist'")[0][0], 4 * n)
