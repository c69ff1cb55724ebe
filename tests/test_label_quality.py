"""Label quality from the G answers (curate/label_quality.py), the label_noise filter that reads it,
and cleanlab beside it on the same answers. Numbers in the comments are worked out by hand."""

from __future__ import annotations

import builtins
import math

import duckdb
import numpy as np
import polars as pl
import pytest

from core.models.fake import FakeBackend
from core.workspace import Workspace
from curate.label_quality import (
    CleanlabMissing,
    cleanlab_inputs,
    cleanlab_scores,
    consensus,
    label_quality,
    label_quality_frame,
)
from curate.score import ScoreConfig, run_score
from curate.tier import NOISE_QUALITY, TierConfig, TierError, run_tier, tier
from pipelines import synth
from pipelines.curation import convert_entries

G = 8
A = [0.0, 0.0, 10.0, 10.0]  # the annotation of most samples below
RIGHT = [5.0, 0.0, 15.0, 10.0]  # where the object "really" is: IoU with A = 50 / 150 = 1/3


def _need_cleanlab() -> None:
    """cleanlab is the optional extra (and the dev extra): skipped without it, except in CI."""
    import importlib.util
    import os

    if importlib.util.find_spec("cleanlab") is None:
        if os.environ.get("CI") == "true":
            pytest.fail("cleanlab is missing under CI=true: the dev extra installs it")
        pytest.skip("cleanlab is the optional extra: pip install '.[noise]'")


def answers(boxes, k=G):
    return [np.array([b], dtype=np.float64) for b in boxes] if boxes else [np.zeros((0, 4))] * k


# ----------------------------------------------------------------------------------------------
# the pure score, by hand


def test_shifted_annotation_under_confident_agreeing_answers_is_a_location_issue():
    # 8 identical answers at p = 1: one cluster, support 8/8 = 1, rho = 1; u = IoU(RIGHT, A) = 1/3
    # location evidence = 1 * (1 - (1/3) / 1) = 2/3, so label_quality = 1/3
    lq = label_quality(np.array([A]), answers([RIGHT] * G), np.ones(G), np.ones(G, bool))
    assert math.isclose(lq.quality, 1 / 3) and lq.issue == "location"
    assert np.allclose(lq.consensus.boxes, [RIGHT]) and np.allclose(lq.consensus.support, [1.0])
    # half as confident (p = 0.5 each): support 0.5, evidence 1/3, quality 2/3
    half = label_quality(np.array([A]), answers([RIGHT] * G), np.full(G, 0.5), np.ones(G, bool))
    assert math.isclose(half.quality, 2 / 3) and half.issue == "location"
    # the same answers on the right annotation: nothing to say
    clean = label_quality(np.array([RIGHT]), answers([RIGHT] * G), np.ones(G), np.ones(G, bool))
    assert clean.quality == 1.0 and clean.issue is None


def test_location_evidence_is_measured_against_the_answers_own_spread():
    # four answers at RIGHT, four 1 px to its right (IoU 90/110 = 0.82: one cluster, support 1);
    # consensus [5.5, 0, 15.5, 10], each answer at IoU 95/105 = 0.905 with it (rho); u = IoU(C, A)
    # = 45/155 = 0.290; evidence 1 - 0.290/0.905 = 0.679, so label_quality = 0.321
    moved = [RIGHT[0] + 1, 0.0, RIGHT[2] + 1, 10.0]
    lq = label_quality(np.array([A]), answers([RIGHT] * 4 + [moved] * 4), np.ones(G), np.ones(G, bool))
    assert np.allclose(lq.consensus.boxes, [[5.5, 0.0, 15.5, 10.0]])
    assert math.isclose(lq.consensus.rho[0], 95 / 105)
    assert math.isclose(lq.quality, (45 / 155) / (95 / 105)) and lq.issue == "location"


def test_relabelled_annotation_is_a_label_issue():
    # the answers find the annotated box (u = 1: no location evidence) and every label disagrees:
    # label evidence = (1/G) sum w = 8 * 0.5 / 8 = 0.5, so label_quality = 0.5
    lq = label_quality(np.array([A]), answers([A] * G), np.full(G, 0.5), np.zeros(G, bool))
    assert math.isclose(lq.quality, 0.5) and lq.issue == "label"
    # three of eight disagree at p = 1: evidence 3/8
    ok = np.array([False] * 3 + [True] * 5)
    assert math.isclose(label_quality(np.array([A]), answers([A] * G), np.ones(G), ok).quality, 5 / 8)


def test_an_object_the_annotation_lacks_is_missing():
    # ground sample: every answer draws the annotated box and a second one; the second cluster has
    # support 1 and no annotated box to match: missing evidence 1, label_quality 0
    other = [40.0, 40.0, 60.0, 60.0]
    two = [np.array([A, other]) for _ in range(G)]
    lq = label_quality(np.array([A]), two, np.ones(G), np.ones(G, bool))
    assert lq.quality == 0.0 and lq.issue == "missing" and len(lq.consensus.boxes) == 2


def test_scattered_answers_on_a_clean_sample_are_not_flagged():
    # answers around A, each moved 4 px its own way: no two meet at IoU >= 0.5 (the closest pairs:
    # 60 / 140 = 0.43). The medoid is a one-axis move (summed IoU with the others 1.54 against the
    # diagonal moves' 1.21); nothing joins it, so its support is 1/8, and with rho = 1 and
    # u = 60 / 140 the evidence is 1/8 * (1 - 0.4286) = 0.071: label_quality 0.929
    d = 4.0
    shifts = [(d, 0), (-d, 0), (0, d), (0, -d), (d, d), (-d, -d), (d, -d), (-d, d)]
    boxes = [[A[0] + x, A[1] + y, A[2] + x, A[3] + y] for x, y in shifts]
    lq = label_quality(np.array([A]), answers(boxes), np.ones(G), np.ones(G, bool))
    cons = consensus(answers(boxes), np.ones(G), np.ones(G, bool))
    assert np.allclose(cons.support, 1 / 8)
    assert math.isclose(lq.quality, 1 - (1 - 60 / 140) / 8) and lq.issue == "location"
    assert lq.quality >= NOISE_QUALITY  # not flagged at the default threshold
    # confident agreement on the same spot would be (the shifted case above)
    assert label_quality(np.array([A]), answers([boxes[0]] * G), np.ones(G), np.ones(G, bool)).quality < 0.5


def test_no_parsed_answer_is_no_evidence():
    lq = label_quality(np.array([A]), answers(None), np.zeros(G), np.ones(G, bool), G)
    assert lq.quality == 1.0 and lq.issue is None and len(lq.consensus.boxes) == 0


def _rollouts(groups: dict[str, tuple[list, float, bool]]) -> pl.DataFrame:
    rows = []
    for sid, (boxes, lp, ok) in groups.items():
        for k, b in enumerate(boxes):
            rows.append(
                dict(
                    sample_id=sid,
                    k=k,
                    parsed_ok=b is not None,
                    boxes=[b] if b is not None else [],
                    iou=0.0,
                    mean_logprob=lp,
                    label_ok=ok,
                )
            )
    return pl.DataFrame(
        rows,
        schema={
            "sample_id": pl.String,
            "k": pl.Int32,
            "parsed_ok": pl.Boolean,
            "boxes": pl.List(pl.Array(pl.Float64, 4)),
            "iou": pl.Float64,
            "mean_logprob": pl.Float64,
            "label_ok": pl.Boolean,
        },
    )


def _samples(ids, boxes=None) -> pl.DataFrame:
    return pl.DataFrame(
        {
            "sample_id": ids,
            "category": ["car"] * len(ids),
            "boxes": [[b] for b in (boxes or [A] * len(ids))],
        },
        schema={"sample_id": pl.String, "category": pl.String, "boxes": pl.List(pl.Array(pl.Float64, 4))},
    )


def test_label_quality_frame_reads_rollout_rows():
    ro = _rollouts(
        {
            "shifted": ([RIGHT] * G, math.log(0.5), True),  # quality 2/3 (p = 0.5)
            "relabelled": ([A] * G, 0.0, False),  # quality 0
            "half_parsed": ([RIGHT, None] * 4, 0.0, True),  # support 4/8: evidence 1/3, quality 2/3
            "no_logprob": ([RIGHT] * G, None, True),  # exp taken as 1: quality 1/3
        }
    )
    got = {
        r["sample_id"]: r
        for r in label_quality_frame(ro, _samples(ro["sample_id"].unique().to_list())).to_dicts()
    }
    assert (
        math.isclose(got["shifted"]["label_quality"], 2 / 3) and got["shifted"]["label_issue"] == "location"
    )
    assert got["relabelled"]["label_quality"] == 0.0 and got["relabelled"]["label_issue"] == "label"
    assert math.isclose(got["half_parsed"]["label_quality"], 2 / 3)
    assert math.isclose(got["no_logprob"]["label_quality"], 1 / 3)


# ----------------------------------------------------------------------------------------------
# the filter


def test_label_noise_fires_on_label_quality_and_falls_back_without_it():
    ro = _rollouts({"shifted": ([RIGHT] * G, 0.0, True), "clean": ([A] * G, 0.0, True)})
    from curate.tier import answer_evidence

    scores = pl.DataFrame(
        {
            "sample_id": ["shifted", "clean"],
            "iou_mean": [1 / 3, 1.0],
            "iou_var": [0.0, 0.0],
            "iou_max": [1 / 3, 1.0],
            "s_diff": [0.6, 0.1],
            "label_quality": [1 / 3, 1.0],
        }
    )
    samples = pl.DataFrame(
        {
            "sample_id": ["shifted", "clean"],
            "dataset": ["coda", "coda"],
            "rel_size": [0.01, 0.01],
            "occlusion": [None, None],
            "expr_tokens": [2, 2],
            "expr_spatial": [0, 0],
            "expr_attr": [0, 0],
        },
        schema_overrides={"occlusion": pl.Float64},
    )
    ev = answer_evidence(
        ro.with_columns(iou=pl.when(pl.col("sample_id") == "clean").then(1.0).otherwise(1 / 3))
    )
    got = {r["sample_id"]: r for r in tier(scores, samples, ev, TierConfig(), "r").table.to_dicts()}
    assert got["shifted"]["filter_reason"] == "label_noise" and not got["shifted"]["kept"]
    assert got["clean"]["filter_reason"] == "no_signal_right"
    # a lower threshold lets it through; --noise-quality is checked
    lower = tier(scores, samples, ev, TierConfig(noise_quality=0.3), "r").table
    assert lower.filter(pl.col("sample_id") == "shifted")["filter_reason"].item() is None
    with pytest.raises(TierError, match="noise-quality"):
        TierConfig(noise_quality=1.5)
    # scores folded before label quality was kept: the older rule (IoU 1/3 >= noise_miss: not noise)
    old = tier(scores.drop("label_quality"), samples, ev, TierConfig(), "r").table
    assert old.filter(pl.col("sample_id") == "shifted")["filter_reason"].item() is None


class TruthOracle(FakeBackend):
    """The fake backend answering the *true* boxes (jittered by 2%), not the annotation's: what a
    model that has learnt the objects would say about a corrupted label."""

    def __init__(self, truth: dict[str, list]):
        super().__init__(mix=(1.0, 0.0, 0.0), spread=0.0)
        self.truth = truth

    def sample(self, requests, n_samples, gen):
        from dataclasses import replace

        return super().sample(
            [replace(r, boxes=self.truth.get(r.key, r.boxes)) for r in requests], n_samples, gen
        )


def _true_boxes(ws: Workspace, latent) -> tuple[dict[str, list], set[str]]:
    """Per refcoco sample: its targets' true boxes (latent orig_bbox) and whether one was moved."""
    lat = pl.read_parquet(latent).filter(pl.col("dataset") == "refcoco")
    with ws.connect(read_only=True) as con:
        tg = pl.from_arrow(
            con.sql(
                "SELECT s.sample_id, o.source_id, i.file_name FROM samples s, unnest(s.object_ids) AS u(oid) "
                "JOIN objects o ON o.object_id = u.oid JOIN images i ON i.image_id = o.image_id "
                "WHERE s.dataset = 'refcoco'"
            ).to_arrow_table()
        )
    j = tg.join(lat.select("file_name", "source_id", "orig_bbox", "noise"), on=["file_name", "source_id"])
    truth = {sid: g["orig_bbox"].to_list() for (sid,), g in j.group_by("sample_id")}
    moved = set(j.filter(pl.col("noise").is_in(["shift", "rescale"]))["sample_id"].to_list())
    return truth, moved


@pytest.fixture(scope="module")
def oracle_world(tmp_path_factory):
    """A small generated world (refcoco, 30% of the train boxes corrupted), scored by the truth
    oracle and tiered: (workspace, run id, the samples whose box was shifted or rescaled)."""
    tmp = tmp_path_factory.mktemp("oracle_world")
    data = tmp / "data"
    entries = synth.write_all(data, seed=11, noise=0.3, refer=12, coda=0, bdd_train=0, bdd_val=0, cctsdb=0)
    ws = Workspace(tmp / "ws")
    list(convert_entries(ws, {"refcoco": entries["refcoco"]}))
    truth, moved = _true_boxes(ws, data / "latent.parquet")
    out = run_score(ws, ScoreConfig(model="fake", n_samples=G, dataset="refcoco"), backend=TruthOracle(truth))
    run_tier(ws, TierConfig(), out.run_id)
    return ws, out.run_id, moved


@pytest.mark.slow
def test_label_noise_filter_fires_on_a_generated_corrupted_world(oracle_world):
    ws, run_id, moved = oracle_world
    assert moved, "the world must hold shifted or rescaled boxes"
    con = duckdb.connect(str(ws.db_path), read_only=True)
    rows = con.execute(
        "SELECT sample_id, label_quality, label_issue, filter_reason, kept FROM difficulty WHERE run_id = ?",
        [run_id],
    ).fetchall()
    con.close()
    flagged = {r[0] for r in rows if r[3] == "label_noise"}
    assert all(r[1] is not None for r in rows)
    assert flagged and all(not r[4] for r in rows if r[0] in flagged)  # in the tables, not kept
    tp = len(flagged & moved)
    assert tp / len(moved) >= 0.8 and tp / len(flagged) >= 0.8, (len(moved), len(flagged), tp)
    assert {r[2] for r in rows if r[0] in flagged & moved} == {"location"}
    # and out of the manifests
    from curate.manifest import ManifestConfig, run_manifest

    run_manifest(ws, ManifestConfig(run_ids=(run_id,)))
    listed = set(
        pl.read_parquet(sorted((ws.root / "manifests").glob("stage*.parquet")))["sample_id"].to_list()
    )
    assert listed and not listed & flagged


@pytest.mark.slow
def test_curate_noise_lists_the_likeliest_errors_and_writes_them(oracle_world, tmp_path):
    from typer.testing import CliRunner

    from curate.cli import app

    ws, run_id, moved = oracle_world
    res = CliRunner().invoke(
        app, ["noise", "-w", str(ws.root), "--limit", "5", "-o", str(tmp_path / "n.csv")]
    )
    assert res.exit_code == 0, res.output
    assert "lowest label quality (5 of" in res.output and f"label_quality < {NOISE_QUALITY:g}:" in res.output
    rows = pl.read_csv(tmp_path / "n.csv")
    assert rows["label_quality"].is_sorted() and set(rows.head(3)["sample_id"].to_list()) <= moved
    bad = CliRunner().invoke(app, ["noise", "-w", str(ws.root), "-o", str(tmp_path / "n.txt")])
    assert bad.exit_code == 1 and len(bad.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_curate_noise_puts_cleanlab_beside_it(oracle_world, monkeypatch):
    from typer.testing import CliRunner

    from curate.cli import app

    ws, _, _ = oracle_world
    real = builtins.__import__

    def no_cleanlab(name, *a, **kw):
        if name.startswith("cleanlab"):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_cleanlab)
    res = CliRunner().invoke(app, ["noise", "-w", str(ws.root), "--cleanlab"])
    assert res.exit_code == 1 and "pip install '.[noise]'" in res.output and "Traceback" not in res.output
    monkeypatch.undo()
    _need_cleanlab()
    res = CliRunner().invoke(app, ["noise", "-w", str(ws.root), "--cleanlab", "--limit", "3"])
    assert res.exit_code == 0, res.output
    assert "cleanlab find_label_issues:" in res.output and "Spearman of the two scores" in res.output


@pytest.fixture(scope="module")
def greedy_world(oracle_world, tmp_path_factory):
    """A copy of the oracle world (its other tests read the latest run) with, made by `curate score`
    and the fake backend (answers near the *annotation*, not the truth), a G = 2 run ``g2`` and then
    a greedy run ``greedy`` of the first GREEDY_LIMIT samples: (workspace, the G-answer run id)."""
    import shutil

    from typer.testing import CliRunner

    from curate.cli import app

    ws, run_id, _ = oracle_world
    copy = Workspace(tmp_path_factory.mktemp("greedy_world") / "ws")
    shutil.copytree(ws.root, copy.root)
    for rid, g, more in (("g2", "2", []), ("greedy", "1", ["--limit", str(GREEDY_LIMIT)])):
        args = ["score", "-w", str(copy.root), "--model", "fake", "--dataset", "refcoco", "--samples", g]
        res = CliRunner().invoke(app, [*args, "--temperature", "0", "--run-id", rid, *more])
        assert res.exit_code == 0, res.output
    return copy, run_id


GREEDY_LIMIT = 10


def _run_rows(ws: Workspace, run_id: str) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(rollouts of ``run_id``, the samples its scores cover: sample_id, category, boxes)."""
    with ws.connect(read_only=True) as con:
        ro = con.sql(
            "SELECT sample_id, k, parsed_ok, boxes, mean_logprob, label_ok FROM rollouts WHERE run_id = $r",
            params={"r": run_id},
        ).to_arrow_table()
        samples = con.sql(
            "SELECT s.sample_id, s.category, s.boxes FROM samples s JOIN scores sc USING (sample_id) "
            "WHERE sc.run_id = $r",
            params={"r": run_id},
        ).to_arrow_table()
    return pl.from_arrow(ro), pl.from_arrow(samples)


@pytest.mark.slow
def test_curate_noise_puts_cleanlab_on_the_greedy_answer_beside_it(greedy_world, tmp_path):
    from typer.testing import CliRunner

    from curate.cli import app

    _need_cleanlab()
    ws, run_id = greedy_world
    args = ["noise", "-w", str(ws.root), "--run-id", run_id, "--cleanlab", "--greedy-run", "greedy"]
    res = CliRunner().invoke(app, [*args, "--limit", "3", "-o", str(tmp_path / "n.parquet")])
    assert res.exit_code == 0, res.output
    rows = pl.read_parquet(tmp_path / "n.parquet")
    greedy, _ = _run_rows(ws, "greedy")
    g_answers, samples = _run_rows(ws, run_id)
    assert greedy.group_by("sample_id").len()["len"].max() == 1 and greedy.height == GREEDY_LIMIT
    n_missing = rows.height - GREEDY_LIMIT
    assert n_missing > 0 and rows["cleanlab_greedy_quality"].null_count() == n_missing
    assert "cleanlab on greedy run greedy (confidence logprob) find_label_issues:" in res.output
    assert f"({n_missing} of {rows.height} samples not in that run: null)" in res.output
    # the greedy columns: cleanlab on the greedy run's one answer per sample, confidence logprob
    got = rows.drop_nulls("cleanlab_greedy_quality").sort("sample_id")
    want = cleanlab_scores(greedy, samples, "logprob").sort("sample_id")
    assert got["sample_id"].to_list() == want["sample_id"].to_list() == sorted(greedy["sample_id"])
    assert np.allclose(got["cleanlab_greedy_quality"], want["cleanlab_quality"])
    assert got["cleanlab_greedy_issue"].to_list() == want["cleanlab_issue"].to_list()
    # which would not hold with the wrong confidence, or with the G answers in the greedy's place
    mine = pl.col("sample_id").is_in(greedy["sample_id"].implode())
    for wrong in (
        cleanlab_scores(greedy, samples, "agreement"),
        cleanlab_scores(g_answers.filter(mine), samples, "logprob"),
    ):
        assert not np.allclose(wrong.sort("sample_id")["cleanlab_quality"], want["cleanlab_quality"])
    # the G-answer columns stay those of the G answers
    assert np.allclose(
        rows.sort("sample_id")["cleanlab_quality"],
        cleanlab_scores(g_answers, samples).sort("sample_id")["cleanlab_quality"],
    )


@pytest.mark.slow
def test_curate_noise_refuses_a_run_that_is_not_greedy_in_one_line(greedy_world):
    from typer.testing import CliRunner

    from curate.cli import app

    _need_cleanlab()
    ws, run_id = greedy_world
    (ws.root / "scores" / "halfway").mkdir(parents=True, exist_ok=True)  # started, never folded
    base = ["noise", "-w", str(ws.root), "--cleanlab"]
    for args, why in (
        (["--run-id", run_id, "--greedy-run", "nosuch"], "--greedy-run nosuch: no score run of that id"),
        (
            ["--run-id", run_id, "--greedy-run", "halfway"],
            "--greedy-run halfway: the score run is not finished",
        ),
        (["--run-id", run_id, "--greedy-run", "g2"], "--greedy-run g2: the run has 2 answers per sample"),
        (["--greedy-run", "greedy"], "--greedy-run greedy: the run selection reads it as the G-answer run"),
    ):
        res = CliRunner().invoke(app, [*base, *args])
        assert res.exit_code == 1 and why in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output


def test_greedy_run_needs_cleanlab(tmp_path):
    from typer.testing import CliRunner

    from curate.cli import app

    res = CliRunner().invoke(app, ["noise", "-w", str(tmp_path), "--greedy-run", "greedy"])
    assert res.exit_code == 1 and "--greedy-run greedy: needs --cleanlab" in res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output


@pytest.mark.slow
def test_the_label_noise_page_draws_the_consensus_and_names_the_kind(oracle_world, tmp_path):
    from core.views import select_runs
    from curate import gallery
    from curate.cards import card_image

    ws, run_id, _ = oracle_world
    with ws.connect(read_only=True) as con:
        sel = select_runs(con, (run_id,))
        sections, _ = gallery.select(con, sel)
    cards = sections["label_noise"]
    assert cards and all(c.consensus_boxes and c.label_issue == "location" for c in cards)
    assert not any(c.consensus_boxes for c in sections["random"] if c.label_quality >= NOISE_QUALITY)
    gallery.write(ws, sel, tmp_path)
    page = (tmp_path / "gallery-label-noise.html").read_text()
    assert "suspected: location" in page and "consensus (solid white)" in page
    # the drawing differs from the same card without the consensus box
    c = cards[0]
    with_box = np.asarray(card_image(c, 360, labels=False))
    c.label_issue = None
    assert not np.array_equal(with_box, np.asarray(card_image(c, 360, labels=False)))


# ----------------------------------------------------------------------------------------------
# cleanlab beside it


def test_cleanlab_inputs_follow_its_format():
    ro = _rollouts({"shifted": ([RIGHT] * G, math.log(0.5), True), "odd": ([A] * 4 + [None] * 4, 0.0, False)})
    ids, labels, preds, classes = cleanlab_inputs(ro, _samples(["shifted", "odd"]))
    assert ids == ["odd", "shifted"] and classes == ["car", "other"]
    assert labels[1]["labels"].tolist() == [0] and labels[1]["bboxes"].shape == (1, 4)
    # every box of every parsed answer, [x1, y1, x2, y2, conf], in its class
    assert preds[1][0].shape == (G, 5) and preds[1][1].shape == (0, 5)
    assert np.allclose(preds[1][0][:, 4], 1.0)  # agreement: all 8 answers draw the box
    assert preds[0][1].shape == (4, 5) and np.allclose(preds[0][1][:, 4], 0.5)  # 4 of 8, labels disagree
    _, _, lp, _ = cleanlab_inputs(ro, _samples(["shifted", "odd"]), confidence="logprob")
    assert np.allclose(lp[1][0][:, 4], 0.5)  # exp(log 0.5)


@pytest.mark.slow
def test_cleanlab_comparison_on_a_small_fixed_set():
    _need_cleanlab()
    groups = {f"clean{i}": ([A] * G, 0.0, True) for i in range(6)}
    groups |= {"shifted": ([RIGHT] * G, 0.0, True), "relabelled": ([A] * G, 0.0, False)}
    ro = _rollouts(groups)
    samples = _samples(sorted(groups))
    cl = {r["sample_id"]: r for r in cleanlab_scores(ro, samples).to_dicts()}
    ours = {r["sample_id"]: r for r in label_quality_frame(ro, samples).to_dicts()}
    assert set(cl) == set(groups)
    assert all(0.0 <= r["cleanlab_quality"] <= 1.0 for r in cl.values())
    clean = min(cl[f"clean{i}"]["cleanlab_quality"] for i in range(6))
    assert cl["shifted"]["cleanlab_quality"] < clean and cl["relabelled"]["cleanlab_quality"] < clean
    assert not any(cl[f"clean{i}"]["cleanlab_issue"] for i in range(6))
    # both rank the two bad labels below every clean one
    assert (
        max(ours["shifted"]["label_quality"], ours["relabelled"]["label_quality"])
        < ours["clean0"]["label_quality"]
    )


def test_without_cleanlab_one_line_names_the_extra(monkeypatch):
    real = builtins.__import__

    def no_cleanlab(name, *a, **kw):
        if name.startswith("cleanlab"):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_cleanlab)
    with pytest.raises(CleanlabMissing) as e:
        cleanlab_scores(_rollouts({"a": ([A] * G, 0.0, True)}), _samples(["a"]))
    assert "[noise]" in str(e.value) and "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------
# choosing the threshold (pipelines/label_threshold.py)


def test_threshold_sweep_and_choice_by_hand():
    from pipelines.label_threshold import choose, sweep

    # four corrupted samples at quality 0.1, 0.3, 0.6, 0.9 and four clean at 0.5, 0.7, 0.8, 0.95
    df = pl.DataFrame(
        {
            "label_quality": [0.1, 0.3, 0.6, 0.9, 0.5, 0.7, 0.8, 0.95],
            "corrupted": [True] * 4 + [False] * 4,
        }
    )
    rows = {r["threshold"]: r for r in sweep(df, [0.2, 0.4, 0.65, 0.92])}
    assert rows[0.2]["precision"] == 1.0 and rows[0.2]["recall"] == 0.25  # flags 0.1
    assert rows[0.65]["flagged"] == 4 and rows[0.65]["precision"] == 0.75  # 0.1, 0.3, 0.6 of 0.1 0.3 0.5 0.6
    # F1 at 0.4: p 1, r 0.5 -> 2/3; at 0.65: p 0.75, r 0.75 -> 0.75; at 0.92: p 4/7, r 1 -> 0.727
    best = choose(list(rows.values()), df.height, min_precision=0.5)
    assert best["threshold"] == 0.65 and math.isclose(best["f1"], 0.75)
    # a precision out of reach: the most precise threshold among those flagging >= 25% (2 of 8): 0.4, p 1
    fallback = choose(list(rows.values()), df.height, min_precision=1.01, min_share=0.25)
    assert fallback["threshold"] == 0.4 and "most precise" in fallback["rule"]


def test_a_database_from_before_label_quality_opens_and_gains_the_columns(tmp_path):
    ws = Workspace(tmp_path)
    with ws.connect():
        pass
    con = duckdb.connect(str(ws.db_path))
    con.execute("DROP VIEW IF EXISTS difficulty")
    con.execute("DROP VIEW IF EXISTS difficulty_live")
    con.execute("DROP TABLE IF EXISTS difficulty_cache")
    con.execute("ALTER TABLE scores DROP COLUMN label_issue")
    con.execute("ALTER TABLE scores DROP COLUMN label_quality")
    con.execute("DELETE FROM difficulty_state")
    assert "label_quality" not in {r[0] for r in con.execute("DESCRIBE scores").fetchall()}
    con.close()
    with ws.connect() as con:  # a writer's open brings it up to date
        cols = [r[0] for r in con.execute("DESCRIBE scores").fetchall()]
        view = {r[0] for r in con.execute("DESCRIBE difficulty").fetchall()}
    assert cols[-2:] == ["label_quality", "label_issue"] and {"label_quality", "label_issue"} <= view


def test_noise_measures_put_cleanlab_on_the_greedy_answers_beside_the_g_answers():
    # claim (c)'s measures (pipelines.label_threshold.noise_measures, what the reproduction reports):
    # the same answers given as the greedy run's measure what the logprob-confidence G side does
    _need_cleanlab()
    from pipelines.label_threshold import noise_measures

    rng = np.random.default_rng(0)
    n = 24
    sids = [f"s{i:02d}" for i in range(n)]
    corrupted = [i % 4 == 0 for i in range(n)]
    samples = pl.DataFrame(
        {
            "sample_id": sids,
            "dataset": ["coda"] * n,
            "task": ["rec"] * n,
            "category": ["car"] * n,
            "boxes": [[[10.0 + i, 10.0, 60.0 + i, 70.0]] for i in range(n)],
            "s_diff": rng.random(n),
            "iou_mean": rng.random(n),
            "label_quality": [None] * n,
            "filter_reason": [None] * n,
        },
        schema_overrides={"label_quality": pl.Float64, "filter_reason": pl.String},
    )
    rows = [
        {
            "sample_id": s,
            "k": k,
            "parsed_ok": True,
            "boxes": [
                [
                    10.0 + i + 25.0 * corrupted[i] + rng.normal(0, 3),
                    10.0,
                    60.0 + i + 25.0 * corrupted[i],
                    70.0,
                ]
            ],
            "mean_logprob": -float(rng.random()),
            "label_ok": True,
        }
        for i, s in enumerate(sids)
        for k in range(8)
    ]
    rollouts = pl.DataFrame(rows)
    truth = pl.DataFrame(
        {"sample_id": sids, "corrupted": corrupted, "noise": ["shift" if c else None for c in corrupted]}
    )
    same, _ = noise_measures(rollouts, samples, truth, greedy_rollouts=rollouts)
    assert same["auroc_noise_cleanlab_greedy"] == same["auroc_noise_cleanlab_logprob"]
    assert same["cleanlab_find_label_issues_greedy"] == same["cleanlab_find_label_issues_logprob"]
    # one answer per sample, one sample not scored: measured on that answer, over the samples it has
    one = rollouts.filter((pl.col("k") == 0) & (pl.col("sample_id") != "s00"))
    greedy, _ = noise_measures(rollouts, samples, truth, greedy_rollouts=one)
    assert greedy["auroc_noise_cleanlab_greedy"] != greedy["auroc_noise_cleanlab_logprob"]
    none, _ = noise_measures(rollouts, samples, truth)
    assert (
        "auroc_noise_cleanlab_greedy" not in none
        and none["auroc_noise_cleanlab"] == same["auroc_noise_cleanlab"]
    )
