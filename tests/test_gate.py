"""The gate of "training that teaches" (pipelines/reproduce/gate.py): its rule, tested before the run it judges."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from pipelines import synth
from pipelines.reproduce import fit, gate
from pipelines.reproduce import run as rp
from pipelines.reproduce.data import HELD_OUT, TRAIN_SIZES


def test_gain_is_the_mean_paired_difference():
    start = np.array([0.0, 0.0])
    runs = np.array([[0.1, 0.3], [0.2, 0.0]])
    g, se = gate.paired_gain(start, runs, n_boot=200)
    assert g == pytest.approx(0.15)
    assert se > 0


def test_a_large_consistent_gain_passes():
    rng = np.random.default_rng(0)
    start = rng.uniform(0, 0.6, 300)
    runs = np.stack([start + 0.08 + rng.normal(0, 0.02, 300) for _ in range(3)])
    v = gate.verdict(start, runs)
    assert v["passed"] and v["gain"] == pytest.approx(0.08, abs=0.01) and v["gain"] > 3 * v["se"]


def test_a_consistent_gain_below_five_points_fails():
    rng = np.random.default_rng(1)
    start = rng.uniform(0, 0.6, 300)
    runs = np.stack([start + 0.03 + rng.normal(0, 0.01, 300) for _ in range(3)])
    v = gate.verdict(start, runs)
    assert not v["passed"] and v["gain"] > 3 * v["se"]


def test_a_large_but_noisy_gain_fails():
    rng = np.random.default_rng(2)
    start = rng.uniform(0, 0.6, 20)
    # one seed far ahead, two behind: the mean gain is 6 points, the seeds disagree
    runs = np.stack([start + 0.5, start - 0.16, start - 0.16])
    v = gate.verdict(start, runs)
    assert v["gain"] == pytest.approx(0.06)
    assert not v["passed"] and v["gain"] < 3 * v["se"]


def test_seed_noise_counts_not_only_the_samples():
    start = np.zeros(500)
    same = np.stack([np.full(500, 0.06)] * 3)
    split = np.stack([np.full(500, 0.16), np.full(500, 0.01), np.full(500, 0.01)])
    assert gate.paired_gain(start, same)[1] == pytest.approx(0.0)
    assert gate.paired_gain(start, split)[1] > 0.02


def test_runs_must_cover_the_starts_samples():
    with pytest.raises(ValueError, match="seeds"):
        gate.paired_gain(np.zeros(3), np.zeros((2, 4)))


def test_selection_never_uses_a_gate_seed():
    assert gate.SELECTION_SEED not in gate.GATE_SEEDS and gate.GATE.seeds == gate.GATE_SEEDS
    names = {gate.grpo_job(k, gate.SELECTION_SEED).name for k in gate.CANDIDATES}
    assert len(names) == len(gate.CANDIDATES)  # every candidate runs under its own name


@pytest.mark.slow
def test_quick_gate_writes_the_record_the_issue_names(tmp_path, capsys):
    rc = gate.main(["--quick", "--work", str(tmp_path / "w"), "--out", str(tmp_path / "out"), "--jobs", "1"])
    assert rc == 0
    rec = json.loads((tmp_path / "out" / "gate.json").read_text())
    for key in (
        "start_val_driving_miou",
        "grpo_val_driving_miou",
        "sft_val_driving_miou",
        "grpo_se",
        "sft_se",
    ):
        assert 0.0 <= rec[key] <= 1.0
    assert len(rec["model"]) == 64
    assert {"steps", "prompts_per_step", "lr", "temperature", "beta"} <= set(rec["budget"])
    assert len(rec["selection"]["grpo"]) == 2 and "passed" in rec
    md = (tmp_path / "out" / "gate.md").read_text()
    assert "grounding checkpoint (start)" in md and "gate: GRPO random" in md
    # every run's curve: from the start to its own end, and the picture beside the table
    assert len(rec["curves"]) == 2 + 1 + 2 * len(gate.QUICK.seeds)
    for c in rec["curves"].values():
        assert c["val"][0] == [0, rec["start_val_driving_miou"]] and c["val"][-1][0] == rec["budget"]["steps"]
        if c["kind"] == "grpo":  # its kept checkpoint before the end is evaluated too
            assert len(c["val"]) == 3 and 0 < c["val"][1][0] < rec["budget"]["steps"]
        else:  # an SFT run keeps a snapshot each quarter (here each of its 4 steps): all evaluated
            assert [p[0] for p in c["val"]] == [0, 1, 2, 3, rec["budget"]["steps"]]
    first = rec["curves"][gate.grpo_job(gate.CANDIDATES[0], gate.SELECTION_SEED).name]
    assert first["val"][-1][1] == rec["selection"]["grpo"][0]["val_driving_miou"]
    assert "Curves (`gate-curve.png`)" in md
    # the gate arms' gains on what base-refer never saw, beside the rest
    assert set(rec["held_out"]) == set(HELD_OUT)
    for arms in rec["held_out"].values():
        assert set(arms) == {"grpo", "sft"}
        assert sum(arms["grpo"][side][2] for side in ("unseen", "seen")) == rec["n_val_driving"]
    assert "Gain by held-out factor" in md
    # does each arm learn its train prompts or the task (pipelines/reproduce/fit.py)
    fit_argv = ["--gate", str(tmp_path / "out" / "gate.json"), "--work", str(tmp_path / "w")]
    assert fit.main(fit_argv) == 0
    f = json.loads((tmp_path / "out" / "fit.json").read_text())
    pool = pl.read_parquet(tmp_path / "w" / "manifests" / gate.RANDOM_PLAN / "stage1.parquet")
    assert f["n_train_driving"] == pool.height  # every sample random mixing draws from
    assert f["n_val_driving"] == rec["n_val_driving"] and f["model"] == rec["model"]
    for kind in ("grpo", "sft"):
        a = f["arms"][kind]
        assert a["seeds"] == len(gate.QUICK.seeds) and isinstance(a["learns_prompts_beyond_task"], bool)
        assert a["val_gain"] == pytest.approx(rec["arms"][kind]["gain"])  # the gate's own val gain
        assert a["train_gain"] == pytest.approx(a["train_driving_miou"] - f["start_train_driving_miou"])
    cached = sorted((tmp_path / "w" / "evals").glob("*-train.json"))
    assert len(cached) == 1 + 2 * len(gate.QUICK.seeds)  # the start and each arm's runs
    stamps = [p.stat().st_mtime_ns for p in cached]
    assert fit.main(fit_argv) == 0 and [p.stat().st_mtime_ns for p in cached] == stamps  # not again
    assert "| SFT |" in (tmp_path / "out" / "fit.md").read_text()
    assert (tmp_path / "out" / "fit.png").stat().st_size > 5_000
    # and SFT trained again on half the pool: the share of each dataset, drawn once, nested in a
    # smaller share, the full pool's run of that seed as the last point
    assert fit.main([*fit_argv, "--pools", "0.5", "--jobs", "1"]) == 0
    half = pl.read_parquet(tmp_path / "w" / "manifests" / fit.pool_plan(0.5) / "stage1.parquet")
    by = {d: n for d, n in pool.group_by("dataset").len().iter_rows()}
    drawn = {d: n for d, n in half.group_by("dataset").len().iter_rows()}
    assert drawn.keys() == by.keys() and all(abs(drawn[d] - by[d] / 2) <= 0.5 for d in by)
    rp.untiered_manifest(tmp_path / "w", "quarter", rp.DRIVING, "coda", 4, "test", fraction=0.25)
    quarter = pl.read_parquet(tmp_path / "w" / "manifests" / "quarter" / "stage1.parquet")
    assert set(quarter["sample_id"]) < set(half["sample_id"]) < set(pool["sample_id"])
    f = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert [q["n_train"] for q in f["pools"]["points"]] == [half.height, pool.height]
    assert f["pools"]["seed"] == gate.QUICK.seeds[0] and "arms" in f  # the fit is kept beside it
    assert f["pools"]["points"][-1]["val_gain"] == pytest.approx(rec["arms"]["sft"]["gain"])
    sft_seed = gate.sft_job({"sft_lr": rec["budget"]["sft_lr"]}, gate.QUICK.seeds[0]).name
    assert [q["run"] for q in f["pools"]["points"]] == [f"{sft_seed}-pool0.5", sft_seed]
    assert "SFT's val gain by the size of its train pool" in (tmp_path / "out" / "fit.md").read_text()
    # and on a pool twice the gate's: a larger benchmark, the same val samples, judged against the line
    halved = f["pools"]["points"][0]
    assert fit.main([*fit_argv, "--pools", "0.5,2", "--jobs", "1"]) == 0
    f = json.loads((tmp_path / "out" / "fit.json").read_text())

    def train_images(work):
        latent = pl.read_parquet(work / "data" / "latent.parquet")
        driving = latent.filter(pl.col("split") == "train", pl.col("dataset").is_in(list(rp.DRIVING)))
        return {(d, f) for d, f in driving.select("dataset", "file_name").iter_rows()}

    sizes = json.loads((tmp_path / "w" / "pool-x2" / "data" / synth.MARKER).read_text())["sizes"]
    assert sizes == gate.QUICK.sizes | {k: 2 * gate.QUICK.sizes[k] for k in TRAIN_SIZES}
    # the gate's train scenes, and more
    assert train_images(tmp_path / "w") < train_images(tmp_path / "w" / "pool-x2")
    doubled = pl.read_parquet(tmp_path / "w" / "manifests" / fit.pool_plan(2) / "stage1.parquet")
    assert [q["n_train"] for q in f["pools"]["points"]] == [half.height, pool.height, doubled.height]
    assert doubled.height > pool.height and f["pools"]["points"][0] == halved  # the half pool: reused
    two = f["pools"]["points"][-1]
    assert two["run"] == f"{sft_seed}-pool2" and two["line"] in ("on", "below", "above")
    curve = f["pools"]
    assert two["predicted"] == pytest.approx(
        curve["intercept"] + curve["gain_per_doubling"] * np.log2(two["n_train"])
    )
    assert curve["gain_per_doubling"] == pytest.approx(
        fit.pool_curve([halved, f["pools"]["points"][1]])["gain_per_doubling"]
    )
    assert "Larger pools" in (tmp_path / "out" / "fit.md").read_text()
    # a confirmation gate: the knobs this record chose, at another budget, on fresh seeds
    argv = ["--quick", "--budget-from", str(tmp_path / "out" / "gate.json"), "--steps", "2", "--seeds", "5"]
    rc = gate.main([*argv, "--work", str(tmp_path / "c"), "--out", str(tmp_path / "c-out"), "--jobs", "1"])
    assert rc == 0
    conf = json.loads((tmp_path / "c-out" / "gate.json").read_text())
    assert conf["selection"] == {"from": str(tmp_path / "out" / "gate.json"), "grpo": [], "sft": []}
    assert conf["budget"] == rec["budget"] | {"steps": 2}
    assert conf["arms"]["grpo"]["seeds"] == 1 and "passed" in conf
    knobs = {k: rec["budget"][k] for k in ("lr", "temperature", "beta")}
    names = {gate.grpo_job(knobs, 5).name, gate.sft_job({"sft_lr": rec["budget"]["sft_lr"]}, 5).name}
    assert set(conf["curves"]) == names  # its two runs, no selection runs
    assert "A confirmation gate" in (tmp_path / "c-out" / "gate.md").read_text()
    # a confirmation on a benchmark with twice the driving train images: more to draw from, the same
    # val samples to judge on
    rc = gate.main(
        [
            *argv,
            "--train-multiple",
            "2",
            "--work",
            str(tmp_path / "c2"),
            "--out",
            str(tmp_path / "c2-out"),
            "--jobs",
            "1",
        ]
    )
    assert rc == 0
    twice = json.loads((tmp_path / "c2-out" / "gate.json").read_text())
    assert twice["sizes"] == gate.QUICK.sizes | {k: 2 * gate.QUICK.sizes[k] for k in TRAIN_SIZES}
    assert twice["train_multiple"] == 2 and conf["train_multiple"] == 1 and twice["budget"] == conf["budget"]

    def val_ids(work):
        return gate.driving_iou(work / "evals" / "start-val.json")["sample_id"].to_list()

    assert (
        val_ids(tmp_path / "c2") == val_ids(tmp_path / "c")
        and twice["n_val_driving"] == conf["n_val_driving"]
    )
    drawn = {
        w: pl.read_parquet(tmp_path / w / "manifests" / gate.RANDOM_PLAN / "stage1.parquet")
        for w in ("c", "c2")
    }
    assert drawn["c2"].height > drawn["c"].height
    assert "On a benchmark with 2 x the driving train images" in (tmp_path / "c2-out" / "gate.md").read_text()
    # a confirmation longer than a session: its finished runs kept in a store, and a new work
    # folder (the next session) restores the grounding stage and every gate run instead of training
    store, kept = tmp_path / "store", [*argv, "--jobs", "1", "--store", str(tmp_path / "store")]
    assert gate.main([*kept, "--work", str(tmp_path / "k1"), "--out", str(tmp_path / "k1-out")]) == 0
    assert {p.name for p in store.glob("*.json.gz")} == {f"{n}.json.gz" for n in [*names, "grounding"]}
    assert gate.main([*kept, "--work", str(tmp_path / "k2"), "--out", str(tmp_path / "k2-out")]) == 0
    # nothing trained again: no run wrote metrics, the grounding folder holds its restored model only
    assert not list((tmp_path / "k2" / "ws" / "runs").rglob("metrics.jsonl"))
    again = json.loads((tmp_path / "k2-out" / "gate.json").read_text())
    capsys.readouterr()  # a restored gate has no models to judge its fit on: said in one line
    assert fit.main(["--gate", str(tmp_path / "k2-out" / "gate.json"), "--work", str(tmp_path / "k2")]) == 1
    assert "nogatearmhasitsmodelshere" in "".join(capsys.readouterr().err.split())
    first = json.loads((tmp_path / "k1-out" / "gate.json").read_text())
    assert again["arms"] == first["arms"]
    assert again["start_val_driving_miou"] == first["start_val_driving_miou"]
    for name in names:  # the training curve read back from the restored record; the val curve's end
        a, b = again["curves"][name], first["curves"][name]
        assert {k: v for k, v in a.items() if k != "val"} == {k: v for k, v in b.items() if k != "val"}
        assert a["val"][-1] == b["val"][-1]
    # the same confirmation with the SFT arm on soft coordinate targets: the grounding stage and
    # GRPO restored from the store (their keys do not hold the SFT knob), only the SFT run trains;
    # the tiny model writes coordinates in digits, so that run fails in one line naming why
    soft = [
        *kept,
        "--sft-coord-sigma",
        "15",
        "--work",
        str(tmp_path / "k3"),
        "--out",
        str(tmp_path / "k3-out"),
    ]
    capsys.readouterr()
    assert gate.main(soft) == 1
    said = "".join(capsys.readouterr().err.split())  # rich wraps its lines, even inside a word
    soft_sft = gate.sft_job({"sft_lr": rec["budget"]["sft_lr"], "sft_coord_sigma": 15.0}, 5)
    assert soft_sft.overrides["sft_coord_sigma"] == 15.0 and soft_sft.name not in names
    assert not list((tmp_path / "k3" / "ws" / "runs").rglob("metrics.jsonl"))  # GRPO restored
    assert f"job{soft_sft.name}failed:--coord-sigmaneedsamodelthatwriteseachcoordinate" in said
    assert (tmp_path / "out" / "gate-curve.png").stat().st_size > 10_000


def _metrics(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_train_curve_bins_by_100_steps_and_keeps_a_resumed_steps_last_value(tmp_path):
    rows = [{"step": t, "iou": 0.1} for t in range(1, 151)] + [
        {"step": t, "iou": 0.3} for t in range(101, 251)
    ]
    rows.insert(5, {"step": 5, "iou": None})  # a step without the key is skipped, not a zero
    curve = gate.train_curve(rows, "iou")
    assert curve == pytest.approx([0.1, 0.3, 0.3])


def test_run_rows_read_the_run_folder_else_the_restored_record(tmp_path):
    rows = [{"step": 1, "iou": 0.1}, {"step": 2, "iou": 0.2}]
    record = {"metrics": [{"step": 1, "iou": 0.5}]}
    # a run restored from the store has no run folder: its record's copy of the metrics stands in
    assert gate.run_rows(tmp_path, "gate-grpo-a-s4", record) == record["metrics"]
    run = tmp_path / "ws" / "runs" / "gate-grpo-a-s4"
    run.mkdir(parents=True)
    _metrics(run / "metrics.jsonl", rows)
    assert gate.run_rows(tmp_path, "gate-grpo-a-s4", record) == rows
    assert gate.run_rows(tmp_path, "gate-sft-b-s4", {}) == []


def test_curve_table_has_a_column_per_checkpoint_and_per_100_steps():
    curves = {
        "gate-grpo-a-s0": {
            "kind": "grpo",
            "val": [[0, 0.29], [450, 0.31], [600, 0.32]],
            "rollout_iou_per_100": [0.2, 0.25],
        },
        "gate-sft-b-s0": {"kind": "sft", "val": [[0, 0.29], [600, 0.31]], "loss_per_100": [1.5]},
    }
    lines = gate.curve_table(curves)
    header, rows = lines[2], lines[4:]
    assert header.count("|") == 1 + 1 + 3 + 2
    assert all(r.count("|") == header.count("|") for r in rows)
    assert "| grpo-a-s0 | 29.0 | 31.0 | 32.0 | 20.0 | 25.0 |" == rows[0]
    assert rows[1].startswith("| sft-b-s0 | 29.0 | - | 31.0 | 1.500 |")


def test_held_out_table_says_gain_spread_and_count_per_side():
    held = {
        "fog": {
            "grpo": {"unseen": [0.021, 0.004, 40], "seen": [0.035, 0.002, 361]},
            "sft": {"unseen": [None, None, 0], "seen": [0.02, 0.0, 401]},
        }
    }
    rows = gate.held_out_table(held)[4:]
    assert rows == [
        "| fog | GRPO | +2.1 ± 0.4 (40) | +3.5 ± 0.2 (361) |",
        "| fog | SFT | - | +2.0 ± 0.0 (401) |",
    ]


def test_a_confirmation_gate_takes_the_records_knobs_and_fresh_seeds_only(tmp_path):
    import typer

    fixed = gate.fixed_budget(gate.rp.GATE_RECORD, gate.GATE)  # the committed record
    rec = json.loads(gate.rp.GATE_RECORD.read_text())["budget"]
    assert {k: fixed[k] for k in ("lr", "temperature", "beta", "sft_lr")} == {
        k: rec[k] for k in ("lr", "temperature", "beta", "sft_lr")
    }
    s, name = gate.confirmation_settings(gate.GATE, 2400, "4,5,6")
    assert (s.steps, s.seeds, name) == (2400, (4, 5, 6), "gate-confirm-2400")
    assert s.prompts_per_step == gate.GATE.prompts_per_step and s.group_size == gate.GATE.group_size
    for steps, seeds in ((2400, "3,4,5"), (2400, "0"), (2400, ""), (None, "4"), (0, "4"), (2400, "a")):
        with pytest.raises(typer.BadParameter):
            gate.confirmation_settings(gate.GATE, steps, seeds)
    with pytest.raises(ValueError, match="no gate record"):
        gate.fixed_budget(tmp_path / "none.json", gate.GATE)
    # knobs chosen for another starting model are refused
    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({**json.loads(gate.rp.GATE_RECORD.read_text()), "model": "0" * 64}))
    with pytest.raises(ValueError, match="the gate ran on model 000000000000"):
        gate.fixed_budget(foreign, gate.GATE)
    # the command says so in one line and starts nothing
    work = tmp_path / "w"
    argv = ["--budget-from", str(gate.rp.GATE_RECORD), "--steps", "2400", "--work", str(work)]
    assert gate.main([*argv, "--seeds", "2,4"]) == 2
    assert gate.main([*argv, "--seeds", "4", "--select-only"]) == 2
    assert gate.main(["--steps", "2400", "--work", str(work)]) == 2
    assert gate.main(["--train-multiple", "2", "--work", str(work)]) == 2  # not without --budget-from
    assert gate.main([*argv, "--seeds", "4", "--train-multiple", "0"]) == 2
    assert (
        gate.main(
            [
                "--budget-from",
                str(tmp_path / "none.json"),
                "--steps",
                "9",
                "--seeds",
                "4",
                "--work",
                str(work),
            ]
        )
        == 2
    )
    assert not work.exists()


def _eval_file(path, ious):
    """An evaluation file as ``rp._evaluate`` writes it, its driving samples only."""
    samples = [
        {"sample_id": f"s{i}", "dataset": "coda", "split": "val", "task": "rec", "iou": x, "ok": True}
        for i, x in enumerate(ious)
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"samples": samples}))
    return str(path)


def test_a_confirmation_can_choose_sfts_lr_again_on_a_seed_of_its_own(tmp_path, monkeypatch):
    import typer

    assert gate.SFT_RESELECTION_SEED not in (gate.SELECTION_SEED, *gate.GATE_SEEDS, 4, 5, 6)
    assert gate.sft_lr_list(None, (4, 5, 6)) == ()
    assert gate.sft_lr_list("5e-5, 2.5e-5", (4, 5, 6)) == (5e-5, 2.5e-5)
    for text, seeds in (
        ("5e-5", (4,)),
        ("5e-5,5e-5", (4,)),
        ("5e-5,-1", (4,)),
        ("a,b", (4,)),
        ("1,2", (4, 7)),
    ):
        with pytest.raises(typer.BadParameter):
            gate.sft_lr_list(text, seeds)
    assert gate.main(["--sft-lrs", "1e-5,2e-5", "--work", str(tmp_path / "w")]) == 2  # no --budget-from
    assert not (tmp_path / "w").exists()

    # the selection: one SFT run per lr on the selection's seed, with the confirmation's sigma; the
    # best on driving val wins and a tie goes to the earlier lr (the incumbent, listed first)
    trained = []
    mious = {5e-5: 0.30, 2.5e-5: 0.32, 1.25e-5: 0.32}

    def fake_train_all(work, s, jobs, n_jobs, console, title, store=None):
        trained.extend(jobs)
        return {
            j.name: {
                "evals": {"val": _eval_file(tmp_path / f"{j.name}.json", [mious[j.overrides["sft_lr"]]] * 3)}
            }
            for j in jobs
        }

    monkeypatch.setattr(gate.rp, "train_all", fake_train_all)
    fixed = {"sft_lr": 5e-5, "sft_coord_sigma": 15.0, "sft_lrs": [5e-5, 2.5e-5, 1.25e-5]}
    s = gate.confirmation_settings(gate.GATE, 2400, "4,5,6")[0]
    chosen, rows, jobs, _ = gate.reselect_sft(tmp_path, s, 3, None, fixed, None)
    assert chosen == {"sft_lr": 2.5e-5, "sft_coord_sigma": 15.0}
    assert [r["val_driving_miou"] for r in rows] == pytest.approx([0.30, 0.32, 0.32])
    assert {j.seed for j in trained} == {gate.SFT_RESELECTION_SEED} and all(j.kind == "sft" for j in trained)
    assert all(j.overrides["sft_coord_sigma"] == 15.0 for j in jobs)
    record = {
        "model": "0" * 64,
        "n_val_driving": 3,
        "start_val_driving_miou": 0.28,
        "rule": {"min_gain": gate.MIN_GAIN, "z": gate.Z},
        "selection": {"from": "g.json", "grpo": [], "sft": rows, "sft_seed": gate.SFT_RESELECTION_SEED},
        "budget": {"steps": 2400, "prompts_per_step": 8, "group_size": 8, "lr": 5e-5, "sft_lr": 2.5e-5},
    }
    md = gate.markdown(record)
    assert "SFT's lr selected again at this budget" in md
    assert md.count(f"| selection: SFT, seed {gate.SFT_RESELECTION_SEED} |") == 3


def test_an_sft_runs_val_curve_reads_its_snapshots(tmp_path):
    job = gate.sft_job({"sft_lr": 5e-5}, 4)
    s = gate.confirmation_settings(gate.GATE, 2400, "4")[0]
    run = tmp_path / "ws" / "runs" / job.name
    for step in (600, 1200):
        (run / "snapshots" / f"step-{step:06d}" / "model").mkdir(parents=True)
        _eval_file(tmp_path / "evals" / f"{job.name}-step{step}-val.json", [0.3 + step / 1e5])
    (run / "snapshots" / "step-001800" / "model.tmp").mkdir(parents=True)  # killed mid-write: none
    end = _eval_file(tmp_path / "end.json", [0.35])
    curve = gate.val_curve(tmp_path, s, job, end, 0.28)
    assert curve == [[0, 0.28], [600, pytest.approx(0.306)], [1200, pytest.approx(0.312)], [2400, 0.35]]
