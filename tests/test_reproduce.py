"""The reproduction benchmark (pipelines/reproduce/data.py), its statistics and the quick end-to-end run."""

from __future__ import annotations

import importlib.util
import json
from itertools import product

import numpy as np
import polars as pl
import pytest

from core.workspace import Workspace
from pipelines.reproduce import data as repro_data
from pipelines.reproduce.metrics import (
    auroc,
    mean_std,
    method_of,
    noise_by_kind,
    seed_spread,
    split_metrics,
    summary,
)
from pipelines.reproduce.run import FULL, GROUNDING_RUN, METHODS, QUICK, Job, _convert, grounding_jobs, jobs
from pipelines.reproduce.verdicts import sweep_verdict, verdict
from train.data import DataError, from_workspace, samples_of

# every method of the comparison, seed 0 (the quick run's one seed)
METHOD_RUNS = tuple(f"{m}-s0" for m in METHODS)
SMALL = {
    "refer": 8,
    "coda_train": 8,
    "coda_val": 3,
    "coda_test": 3,
    "bdd_train": 8,
    "bdd_val": 3,
    "bdd_test": 3,
}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    entries = repro_data.write_benchmark(root / "data", seed=1, noise=0.2, sizes=SMALL)
    ws = Workspace(root / "ws")
    counts = _convert(ws, entries)
    return root, ws, entries, counts


def test_benchmark_has_every_split_in_its_real_format(bench):
    root, ws, entries, counts = bench
    assert (root / "data" / "coda" / "train" / "annotations.json").is_file()
    assert (root / "data" / "bdd100k" / "labels" / "det_20" / "det_test.json").is_file()
    with ws.connect(read_only=True) as con:
        have = set(con.sql("SELECT DISTINCT dataset || '/' || split FROM samples").fetchall())
    want = {
        "coda/train",
        "coda/val",
        "coda/test",
        "bdd100k/train",
        "bdd100k/val",
        "bdd100k/test",
        "refcoco/train",
        "refcoco/val",
        "refcocog/train",
    }
    assert want <= {h[0] for h in have}
    for c in counts.values():  # nothing lost in conversion
        for k in c.values():
            assert k["in"] == k["out"] + k["rejected"]


def test_samples_of_skips_a_split_a_dataset_does_not_have(bench):
    _, ws, *_ = bench
    val = from_workspace(ws, "refcoco", "val")
    with pytest.raises(DataError, match="no samples"):
        from_workspace(ws, "refcocog", "testA")  # refcocog (umd) has val / test, no testA
    got = samples_of(ws, [("refcoco", "val"), ("refcocog", "testA"), ("coda", "test")])
    assert [e.sample_id for e in got[: len(val)]] == [e.sample_id for e in val]
    assert len(got) == len(val) + len(from_workspace(ws, "coda", "test"))


def test_noise_only_in_train_and_at_the_requested_rate(bench):
    root, *_ = bench
    lat = pl.read_parquet(root / "data" / "latent.parquet")
    drive = lat.filter(pl.col("dataset").is_in(["coda", "bdd100k"]))
    assert drive.filter(pl.col("split") != "train")["corrupted"].sum() == 0
    train = drive.filter(pl.col("split") == "train")
    rate = train["corrupted"].mean()
    assert 0.12 < rate < 0.25, rate  # 20% of the plain boxes (trap boxes are never corrupted)
    assert set(train.filter(pl.col("corrupted"))["noise"].unique()) <= {"shift", "rescale", "swap"}


def test_every_sample_finds_its_truth(bench):
    root, ws, *_ = bench
    truth = repro_data.sample_truth(ws, root / "data" / "latent.parquet")
    with ws.connect(read_only=True) as con:
        n = con.execute("SELECT count(*) FROM samples").fetchone()[0]
    assert truth.height == n and truth["sample_id"].n_unique() == n
    assert truth["latent"].is_between(0, 1).all()
    assert not truth.filter(pl.col("split") != "train")["corrupted"].any()
    assert truth.filter(pl.col("split") == "train")["corrupted"].any()
    # tertiles per pool
    for (_, _), g in truth.group_by("dataset", "split"):
        if g.height >= 9:
            share = g["bucket"].value_counts(normalize=True)
            assert share["proportion"].max() < 0.45
    # buckets are a function of (latent, sample id): tied values never split at random
    order = {"easy": 0, "medium": 1, "hard": 2}
    for (_, _), g in truth.group_by("dataset", "split"):
        seq = [order[b] for b in g.sort("latent", "sample_id")["bucket"]]
        assert seq == sorted(seq)
    # a corrupted sample's annotated box differs from the truth, a clean one's does not (much)
    lat = pl.read_parquet(root / "data" / "latent.parquet")
    moved = lat.filter(pl.col("corrupted") & (pl.col("noise") != "swap"))
    assert moved.height and all(
        np.abs(np.array(a) - np.array(b)).max() > 1
        for a, b in zip(moved["bbox"], moved["orig_bbox"], strict=True)
    )
    # harder by construction: smaller targets have a higher size rank
    coda = truth.filter((pl.col("dataset") == "coda") & (pl.col("split") == "train"))
    assert coda.select(pl.corr("size", "r_size", method="spearman")).item() < -0.99


def test_benchmark_is_deterministic_and_refuses_foreign_folders(tmp_path, bench):
    root, *_ = bench
    a = repro_data.write_benchmark(tmp_path / "a", seed=1, noise=0.2, sizes=SMALL)
    assert a.keys() == bench[2].keys()
    h1 = json.loads((tmp_path / "a" / ".synth-complete.json").read_text())["files"]
    h2 = json.loads((root / "data" / ".synth-complete.json").read_text())["files"]
    assert h1 == h2
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("x")
    with pytest.raises(Exception, match="refusing to replace"):
        repro_data.write_benchmark(tmp_path / "mine", sizes=SMALL)
    with pytest.raises(repro_data.BenchmarkError, match="unknown size"):
        repro_data.bench_params(sizes={"cctsdb": 3})


def test_auroc_equals_the_pairwise_definition():
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = rng.integers(0, 5, size=30).astype(float)  # many ties
        y = rng.random(30) < 0.3
        if y.all() or not y.any():
            continue
        pos, neg = s[y], s[~y]
        brute = np.mean([1.0 if p > n else 0.5 if p == n else 0.0 for p, n in product(pos, neg)])
        assert auroc(s, y) == pytest.approx(brute)
    assert auroc([1, 2, 3], [True, True, True]) is None
    assert auroc([1, 2, 3, 4], [False, False, True, True]) == 1.0


def test_mean_std_and_split_metrics():
    assert mean_std([]) == (None, None)
    assert mean_std([0.5]) == (0.5, 0.0)
    m, s = mean_std([0.2, 0.4, None])
    assert m == pytest.approx(0.3) and s == pytest.approx(np.std([0.2, 0.4], ddof=1))
    samples = pl.DataFrame(
        {
            "sample_id": ["a", "b", "c", "d"],
            "dataset": ["coda", "coda", "bdd100k", "refcoco"],
            "split": ["test"] * 3 + ["val"],
            "task": ["rec", "ground", "rec", "rec"],
            "iou": [0.6, 0.2, 0.4, 0.9],
            "ok": [True, True, False, True],
        }
    )
    truth = pl.DataFrame({"sample_id": ["a", "b", "c", "d"], "bucket": ["easy", "hard", "hard", "easy"]})
    m = split_metrics(samples, truth)
    assert m["coda/test"]["acc50"] == 1.0 and m["coda/test"]["miou"] == pytest.approx(0.4)
    assert m["driving"]["n"] == 3 and m["driving"]["acc50"] == 0.5
    assert m["driving/hard"]["miou"] == pytest.approx(0.3) and m["driving/easy"]["n"] == 1
    assert m["refcoco/val"]["acc50"] == 1.0


def test_jobs_cover_methods_seeds_and_sweeps():
    js = jobs(FULL)
    names = {j.name for j in js}
    assert {f"{m}-s{seed}" for m in METHODS for seed in FULL.seeds} <= names
    # power where the claims are: 5 seeds for the arms of claims (a) and (b), 3 for the others
    assert {f"{m}-s{seed}" for m in ("curriculum", "random", "sft") for seed in range(5)} <= names
    assert "hard-only-s3" not in names and "oracle-s4" not in names and len(FULL.main_seeds) >= 5
    assert {method_of(n) for n in METHOD_RUNS} == set(METHODS)
    sweeps = [j for j in js if j.name.startswith("sweep-")]
    # 4 knobs x 3 values, the default value of each shared with curriculum-s0
    assert len(sweeps) == 8 and all(j.evals == ("val",) for j in sweeps)
    stage_jobs = [j for j in sweeps if "stages" in j.name]
    assert {j.plan for j in stage_jobs} == {"curriculum-stages2", "curriculum-stages6"}
    # the quick run: one value beside each default, the same methods
    quick = [j.name for j in jobs(QUICK)]
    assert set(METHOD_RUNS) <= set(quick) and sum(n.startswith("sweep-") for n in quick) == 4
    assert all(isinstance(j, Job) for j in js)
    # the paper's order: every compared run starts from the grounding checkpoint, which alone
    # (and its SFT control) starts from the base model
    assert all(j.start == GROUNDING_RUN for j in js)
    g = grounding_jobs(QUICK)
    assert [j.start for j in g] == ["base", "base"] and {j.kind for j in g} == {"grpo", "sft"}
    assert all(j.plan == GROUNDING_RUN for j in g)


def test_the_main_arms_run_first():
    # a reproduction stopped part-way (it spans sessions at the gate's budget) has claims (a) and
    # (b)'s runs before any other
    names = [j.name for j in jobs(FULL)]
    n_main = 3 * len(FULL.main_seeds)
    assert {method_of(n) for n in names[:n_main]} == {"curriculum", "random", "sft"}
    assert all(method_of(n) not in ("curriculum", "random", "sft") for n in names[n_main:])


def test_a_bad_option_of_a_python_m_job_is_one_usage_line(capsys):
    # every `python -m` job (reproduce, gate, the base-model build, ...) runs through job_main
    from pipelines.reproduce.run import main

    assert main(["--bogus"]) == 2
    err = capsys.readouterr().err
    assert "No such option: --bogus" in err and "Traceback" not in err


def test_a_reproduction_cut_to_some_methods_runs_only_theirs():
    from pipelines.reproduce.run import main, parse_methods, pick_jobs

    assert parse_methods(None) is None
    assert parse_methods("main") == ("curriculum", "random", "sft")
    names = [j.name for j in pick_jobs(FULL, parse_methods("main, hard-only,sweeps"))]
    assert {method_of(n) for n in names if not n.startswith("sweep-")} == {
        "curriculum",
        "random",
        "sft",
        "hard-only",
    }
    assert len(names) == 15 + 3 + 8 and names == [j.name for j in jobs(FULL) if j.name in names]
    assert len(pick_jobs(FULL, parse_methods("all"))) == len(jobs(FULL))
    with pytest.raises(ValueError, match="curiculum: not a method"):
        parse_methods("main,curiculum")
    assert main(["--methods", "curiculum", "--budget", "settings"]) == 2  # click's one-line usage error


def _gate_record(path, model, **over):
    budget = {"steps": 600, "prompts_per_step": 8, "group_size": 8, "lr": 2e-5, "temperature": 0.7}
    rec = {"model": model, "budget": budget | {"beta": 0.0, "sft_lr": 5e-5} | over, "passed": True}
    path.write_text(json.dumps(rec))
    return path


def test_the_full_edition_trains_at_the_budget_the_gate_chose(tmp_path):
    from core.models.backend import embedded_folder
    from core.models.fingerprint import fingerprint_dir
    from pipelines.reproduce.run import gate_settings

    fp = fingerprint_dir(embedded_folder(FULL.base_model))
    s, line = gate_settings(FULL, _gate_record(tmp_path / "gate.json", fp, steps=300, prompts_per_step=4))
    assert (s.steps, s.batch_size, s.group_size, s.prompts_per_step) == (300, 32, 8, 4)
    assert (s.lr, s.temperature, s.beta, s.sft_lr) == (2e-5, 0.7, 0.0, 5e-5)
    assert s.sft_coord_sigma == 0.0  # a record made before the knob existed: plain SFT
    assert s.sweeps["lr"] == (5e-6, 2e-5, 8e-5) and s.sweeps["beta"] == FULL.sweeps["beta"]
    assert "300 steps x 4 prompts" in line and "gate was met" in line
    assert s.sizes == FULL.sizes and "driving train images" not in line
    # a gate judged on more driving train images: the edition runs on that benchmark too
    more = _gate_record(tmp_path / "more.json", fp)
    more.write_text(json.dumps(json.loads(more.read_text()) | {"train_multiple": 2.0}))
    s2, line2 = gate_settings(FULL, more)
    assert s2.sizes == FULL.sizes | {k: 2 * FULL.sizes[k] for k in ("coda_train", "bdd_train")}
    assert "on 2 x the driving train images" in line2
    # a judged gate's gains travel with the budget into the report
    arms = {"grpo": {"gain": 0.031, "se": 0.004}, "sft": {"gain": 0.022, "se": 0.003}}
    rule = {"min_gain": 0.05, "z": 3.0}
    rec = _gate_record(tmp_path / "judged.json", fp)
    rec.write_text(json.dumps(json.loads(rec.read_text()) | {"passed": False, "arms": arms, "rule": rule}))
    line = gate_settings(FULL, rec)[1]
    assert "gate was NOT met (driving val mIoU gain GRPO +3.1 ± 0.4 SE, SFT +2.2 ± 0.3 SE" in line
    assert "bar 5 points and 3 SE" in line
    # the default point of every sweep is the curriculum run itself: no sweep job repeats it
    assert not any(j.name == "sweep-lr-2e-05" for j in jobs(s))
    # the budget is the compared runs'; the grounding stage they start from keeps the gate's own knobs
    g, g_sft = grounding_jobs(s)
    assert g.overrides == {"lr": 2e-4, "beta": 0.04, "temperature": 1.0} and g_sft.overrides == {
        "sft_lr": 2e-4
    }
    assert all(j.overrides == {} for j in grounding_jobs(FULL))  # the gate's grounding job: its key unchanged


def test_a_gate_record_with_soft_coordinate_sft_trains_the_sft_arms_so_and_keeps_earlier_keys(tmp_path):
    from dataclasses import asdict, replace

    from core.models.backend import embedded_folder
    from core.models.fingerprint import fingerprint_dir
    from pipelines.reproduce.gate import fixed_budget
    from pipelines.reproduce.run import gate_settings, job_key, settings_record

    fp = fingerprint_dir(embedded_folder(FULL.base_model))
    rec = _gate_record(tmp_path / "gate.json", fp, sft_coord_sigma=15.0)
    s = gate_settings(FULL, rec)[0]
    assert s.sft_coord_sigma == 15.0 and fixed_budget(rec, FULL)["sft_coord_sigma"] == 15.0
    # the grounding stage's SFT control stays on one-hot targets, its GRPO run holds no SFT knob
    g, g_sft = grounding_jobs(s)
    assert (
        g_sft.overrides == {"sft_lr": 2e-4, "sft_coord_sigma": 0.0} and "sft_coord_sigma" not in g.overrides
    )
    # a setting added after runs were kept: absent from the record where it holds the old value
    # (every kept run's key and every work folder's settings file stay what they were), in it else
    assert settings_record(FULL) == {k: v for k, v in asdict(FULL).items() if k != "sft_coord_sigma"}
    assert settings_record(s)["sft_coord_sigma"] == 15.0
    _work_folder(tmp_path)
    sft = next(j for j in jobs(FULL) if j.kind == "sft")
    plain, soft = (job_key(tmp_path, x, sft) for x in (FULL, replace(FULL, sft_coord_sigma=15.0)))
    assert plain != soft


def test_the_full_edition_refuses_a_missing_or_foreign_gate_record(tmp_path):
    from pipelines.reproduce.run import gate_settings, main

    with pytest.raises(ValueError, match="run `make gate` first"):
        gate_settings(FULL, tmp_path / "none.json")
    with pytest.raises(ValueError, match="the gate ran on model 000000000000"):
        gate_settings(FULL, _gate_record(tmp_path / "g.json", "0" * 64))
    (tmp_path / "bad.json").write_text('{"budget": {"steps": 600}}')
    with pytest.raises(ValueError, match="not a gate record"):
        gate_settings(FULL, tmp_path / "bad.json")
    # the command says so in one line and starts nothing
    assert main(["--gate", str(tmp_path / "none.json"), "--work", str(tmp_path / "w")]) == 2
    assert not (tmp_path / "w").exists()


def test_the_verdict_rule_counts_a_gap_only_beyond_the_seed_spread():
    assert verdict(0.30, 0.20, 0.05) == "agrees"
    assert verdict(0.20, 0.30, 0.05) == "does not reproduce"
    assert verdict(0.23, 0.20, 0.05) == "within noise"
    assert verdict(0.20, 0.23, 0.05) == "within noise"
    assert verdict(0.21, 0.20, 0.0) == "agrees"  # one seed: no spread, every gap counts
    assert verdict(None, 0.2, 0.1) == "not measured"
    runs = {
        f"{m}-s{s}": {"method": m, "test": {"driving": {"miou": v}}}
        for m, vals in (("curriculum", (0.2, 0.4)), ("random", (0.3, 0.3)))
        for s, v in enumerate(vals)
    }
    # pooled over the methods with seeds: sqrt(mean(var)) = sqrt((0.02 + 0) / 2)
    assert seed_spread(runs) == pytest.approx(np.sqrt(0.01))
    rows = [{"value": v, "driving_val_miou": m} for v, m in ((1, 0.20), (2, 0.26), (3, 0.22))]
    assert sweep_verdict(rows, 0.05)["verdict"] == "within noise"
    assert sweep_verdict(rows, 0.01)["verdict"] == "agrees"
    rows[2]["driving_val_miou"] = 0.40
    sv = sweep_verdict(rows, 0.05)
    assert sv["best_other"] == 3 and sv["verdict"] == "does not reproduce"


def test_a_relabel_also_corrupts_the_ground_sample_it_left(bench):
    root, ws, *_ = bench
    truth = repro_data.sample_truth(ws, root / "data" / "latent.parquet")
    lat = pl.read_parquet(root / "data" / "latent.parquet")
    swaps = lat.filter(pl.col("noise") == "swap")
    lost = truth.filter(pl.col("lost_target"))
    assert swaps.height and lost.height  # SMALL at 20% noise relabels some boxes
    assert (lost["task"] == "ground").all() and lost["corrupted"].all()
    assert lost["noise"].str.contains(repro_data.LOST).all()
    with ws.connect(read_only=True) as con:
        got = con.sql(
            "SELECT s.sample_id, s.dataset, s.split, s.category, i.file_name FROM samples s JOIN images i "
            "USING (image_id) WHERE s.task = 'ground'"
        ).pl()
    # every lost sample is the ground sample of a swapped box's original category in its image
    want = got.join(
        swaps.select("dataset", "split", "file_name", pl.col("orig_category").alias("category")).unique(),
        on=["dataset", "split", "file_name", "category"],
    )
    assert set(lost["sample_id"]) == set(want["sample_id"])
    assert truth["latent_unread"].is_between(0, 1).all()


def test_noise_by_kind_counts_each_kind_against_the_clean_samples():
    df = pl.DataFrame(
        {
            "sample_id": list("abcdef"),
            "task": ["rec", "rec", "ground", "ground", "rec", "ground"],
            "noise": ["shift", "swap", "lost", None, None, "shift,lost"],
            "corrupted": [True, True, True, False, False, True],
            "s_diff": [0.9, 0.2, 0.8, 0.1, 0.3, 0.7],
            "h_diff": [0.5] * 6,
            "iou_mean": [0.0, 0.9, 0.1, 0.9, 0.8, 0.2],
            "p_sem": [0.5] * 6,
            "flagged_noise": [True, False, False, True, False, True],
        }
    )
    k = {r["kind"]: r for r in noise_by_kind(df)}
    assert k["shift"]["n"] == 2 and k["lost"]["n"] == 2 and k["swap (rec)"]["n"] == 1
    # a relabelled rec sample keeps its box: its answers hit it (IoU 0.9), so IoU cannot see it
    assert k["shift"]["auroc_s_diff"] == 1.0 and k["swap"]["auroc_s_diff"] == 0.5
    assert k["swap"]["auroc_iou"] == 0.25 and k["shift"]["auroc_iou"] == 1.0
    assert k["shift"]["recall"] == 1.0 and k["shift"]["precision"] == pytest.approx(2 / 3)
    assert (
        k["rescale"]["n"] == 0 and k["rescale"]["auroc_s_diff"] is None and k["rescale"]["precision"] is None
    )


def test_summary_has_exactly_the_tracked_keys():
    val = {
        "rows": [
            {"scorer": "model (S_diff)", "spearman_latent": 0.3, "spearman_unread": 0.1, "auroc_noise": 0.6},
            {
                "scorer": "heuristic (h_diff)",
                "spearman_latent": 0.4,
                "spearman_unread": 0.0,
                "auroc_noise": 0.5,
            },
        ],
        "model_iou_mean": 0.2,
        "share_ever_right": 0.3,
        "share_all_below_0_1": 0.4,
    }
    pred = {"auroc_s_diff": (0.7, 0.0), "auroc_h_diff": (None, None)}
    runs = {"curriculum-s0": {"method": "curriculum", "test": {"driving": {"miou": 0.25}}}}
    s = summary(
        generated_at="2026-01-01T00:00:00+00:00",
        quick=True,
        val=val,
        pred=pred,
        runs=runs,
        verdict_={"seed_spread_driving_miou": 0.0},
        cost_minutes=3.0,
    )
    assert set(s) == {
        "generated_at",
        "quick",
        "seeds",
        "start_driving_miou",
        "scorer",
        "claim_a",
        "claim_b",
        "claim_c",
        "cost_minutes",
    }
    assert s["claim_a"]["grpo_minus_sft_ci"] is None  # no interval without both arms' runs
    assert set(s["claim_b"]) == {
        "curriculum_driving_miou",
        "random_driving_miou",
        "full_driving_miou",
        "easy_only_driving_miou",
        "hard_only_driving_miou",
        "seed_spread_driving_miou",
        "curriculum_minus_random_ci",
    }
    assert set(s["claim_c"]) == {
        "rho_s_diff_latent",
        "rho_h_diff_latent",
        "rho_s_diff_unread_factors",
        "rho_h_diff_unread_factors",
        "auroc_s_diff_test_failure",
        "auroc_h_diff_test_failure",
        "auroc_noise_s_diff",
        "auroc_noise_h_diff",
        "auroc_noise_label_quality",
        "auroc_noise_cleanlab",
        "auroc_noise_cleanlab_greedy",
        "noise_filter_precision",
        "noise_filter_recall",
    }
    assert s["claim_b"]["curriculum_driving_miou"] == 0.25 and s["claim_b"]["random_driving_miou"] is None
    assert s["claim_c"]["auroc_h_diff_test_failure"] is None
    json.dumps(s, allow_nan=False)


@pytest.mark.slow
def test_quick_reproduction_runs_and_the_report_is_complete(tmp_path):
    """`python -m pipelines.reproduce --quick` end to end (what CI runs): every table filled."""
    from rich.console import Console

    from pipelines.reproduce.run import reproduce

    work, out, store = tmp_path / "work", tmp_path / "results", tmp_path / "store"
    line = "budget from the test's gate record; the gate was NOT met"
    log = Console(file=open(tmp_path / "log.txt", "w"))
    rc = reproduce(QUICK, work, out, 2, log, budget_source=line, store=store)
    assert rc == 0, (tmp_path / "log.txt").read_text()[-2000:]
    report = (out / "report.md").read_text()
    # where the budget came from and the gate's verdict, in the report and its results
    assert f"Budget: {line}." in report
    assert json.loads((out / "results.json").read_text())["budget_source"] == line
    for heading in (
        "## Claim (a)",
        "## Claim (b)",
        "## Claim (c)",
        "### learning rate",
        "### IoU reward weight",
        "### KL coefficient",
        "### curriculum stages",
    ):
        assert heading in report
    assert "missing" not in report and "Failed runs" not in report
    assert "QUICK MODE" in report
    for png in ("curves.png", "sweeps.png"):
        assert (out / png).stat().st_size > 10_000
    res = json.loads((out / "results.json").read_text())
    assert not res["failed"]
    assert {"grounding", "grounding-sft", "sft-s0", "curriculum-s0", "sweep-lr-5e-05"} <= set(res["runs"])
    for meth in METHOD_RUNS:
        t = res["runs"][meth]["test"]
        assert {"coda/test", "bdd100k/test", "refcoco/val", "driving/easy"} <= set(t)
    assert res["validity"]["rows"][0]["spearman_latent"] is not None
    # the paper's order: the grounding checkpoint scored the driving data and started every run
    assert res["curation"]["scorer"].endswith("runs/grounding/model")
    assert res["settings"]["grounding_steps"] == QUICK.grounding_steps
    assert len(res["predictive"]["runs"]) == len([m for m in METHODS if m not in ("sft", "oracle", "online")])
    assert "online-s0" in res["runs"] and "vs curriculum" in report  # the online-difficulty arm
    c = json.loads((work / "summary.json").read_text())["claim_c"]
    assert "label_quality" in report and c["auroc_noise_label_quality"] is not None
    # cleanlab beside it on the scorer's greedy answers too: one answer per sample at temperature 0
    greedy = res["curation"]["score_runs"]["greedy"]
    assert greedy == ["bench-coda-train-greedy", "bench-bdd100k-train-greedy"]
    with Workspace(work / "ws").connect(read_only=True) as con:
        runs = con.execute(
            "SELECT n_samples, temperature FROM score_runs WHERE list_contains(?, run_id)", [greedy]
        ).fetchall()
    assert runs == [(1, 0.0), (1, 0.0)]
    if importlib.util.find_spec("cleanlab") is not None:
        assert c["auroc_noise_cleanlab_greedy"] is not None and "cleanlab (greedy answer)" in report
    for csv in (
        "claim_a",
        "claim_b",
        "claim_c",
        "claim_c_noise_kinds",
        "claim_c_label_errors",
        "sweep_lr",
        "sweep_beta",
    ):
        assert pl.read_csv(out / "tables" / f"{csv}.csv").height >= 2
    # the plans: driving rows only, the drop-all-wrong one never holds more rows than the curriculum
    plans = res["curation"]["manifests"]
    assert sum(plans["drop-all-wrong"]["stages"]) <= sum(plans["curriculum"]["stages"])
    g = json.loads((work / "manifests" / "grounding" / "plan.json").read_text())
    assert set(g["params"]["datasets"]) == {"refcoco", "refcoco+", "refcocog"}
    # quick: summary.json in the work folder, not beside the report
    summ = json.loads((work / "summary.json").read_text())
    assert summ["quick"] is True and not (out / "summary.json").exists()
    # cut to the main arms (--methods main): the same runs reused, a report on them alone
    cut = tmp_path / "main-only"
    backfill = tmp_path / "store-2"  # a store that did not exist when they ran: the reused runs go in
    rc = reproduce(
        QUICK,
        work,
        cut,
        2,
        Console(file=open(tmp_path / "log2.txt", "w")),
        ("curriculum", "random", "sft"),
        store=backfill,
    )
    assert rc == 0, (tmp_path / "log2.txt").read_text()[-2000:]
    res2 = json.loads((cut / "results.json").read_text())
    assert {"curriculum-s0", "random-s0", "sft-s0"} <= set(res2["runs"]) and "hard-only-s0" not in res2[
        "runs"
    ]
    assert sorted(p.name for p in backfill.iterdir()) == sorted(
        [f"{n}.json.gz" for n in ("grounding", "grounding-sft", "curriculum-s0", "random-s0", "sft-s0")]
        + ["grounding-model"]
    )
    report2 = (cut / "report.md").read_text()
    assert "## Claim (a)" in report2 and "5 of 5 runs were reused" in report2  # grounding x 2 + the 3 arms
    cut_line = next(ln for ln in report2.splitlines() if ln.startswith("Not run in this edition"))
    assert "hard-only" in cut_line and "online" in cut_line and "sweeps" in cut_line
    assert "curriculum," not in cut_line and "Not run in this edition" not in report  # the full one ran all
    assert summ["scorer"]["mean_iou"] is not None and summ["claim_b"]["curriculum_driving_miou"] is not None
    # the time of each run is recorded as it lands (a stopped invocation keeps what it finished)
    timings = json.loads((work / "timings.json").read_text())
    runs_timed = [t for t in timings if t["phase"] == "train + evaluate"]
    assert len(runs_timed) == len(jobs(QUICK))
    assert len([t for t in timings if t["phase"] == "grounding stage"]) == len(grounding_jobs(QUICK))
    invocation = next(t["seconds"] for t in timings if t["phase"] == "invocation")
    assert 0 < sum(t["seconds"] for t in runs_timed) <= invocation
    # a rerun resumes: every job is found done, nothing retrains, no run time is added
    mtime = (work / "jobs" / "sft-s0.json").stat().st_mtime
    assert reproduce(QUICK, work, out, 2, Console(file=open(tmp_path / "log2.txt", "w"))) == 0
    assert (work / "jobs" / "sft-s0.json").stat().st_mtime == mtime
    again = json.loads((work / "timings.json").read_text())
    assert [t for t in again if t["phase"] == "train + evaluate"] == runs_timed
    assert "scoring " not in (tmp_path / "log2.txt").read_text()  # no scorer restarted for a scored split
    _compute_to_reach(work, tmp_path / "reach")
    _a_clone_restores_every_run(tmp_path, store, res)


def _compute_to_reach(work, out):
    """`python -m pipelines.reproduce.reach` on the finished work folder (issue 31): each arm's
    kept checkpoints evaluated on val, and the steps it needs to reach the lowest arm's end."""
    from pipelines.reproduce import reach

    assert reach.main(["--work", str(work), "--out", str(out)]) == 0
    r = json.loads((out / "reach.json").read_text())
    assert set(r["arms"]) == {"curriculum", "random", "online"} and r["seeds"] == [0]
    for a in r["arms"].values():  # from the start to the run's last step, through a kept checkpoint
        assert a["curve"][0][0] == 0 and a["curve"][-1][0] == QUICK.steps and len(a["curve"]) >= 3
    assert r["target_val_driving_miou"] == min(a["curve"][-1][1] for a in r["arms"].values())
    assert all(a["steps"] is not None and a["steps"] <= QUICK.steps for a in r["arms"].values())
    assert (work / "evals" / f"curriculum-s0-step{QUICK.steps}-val.json").exists()  # cached
    assert "Compute to reach" in (out / "reach.md").read_text()


def _a_clone_restores_every_run(tmp_path, store, res):
    """Another session or clone: a new work folder, the same store; every run is restored from it
    (the grounding checkpoint with its weights, so the curate phase makes the same manifests and
    every compared run's key is the one it was kept under), and nothing trains."""
    from rich.console import Console

    from pipelines.reproduce.run import reproduce

    work2, out2 = tmp_path / "clone", tmp_path / "clone-results"
    assert reproduce(QUICK, work2, out2, 2, Console(file=open(tmp_path / "log3.txt", "w")), store=store) == 0
    assert not (work2 / "logs").exists()  # run_job, which trains, never ran
    res3 = json.loads((out2 / "results.json").read_text())
    assert res3["runs"] == res["runs"]  # every run's curve and evaluations, the starting model's too
    n = len(grounding_jobs(QUICK)) + len(jobs(QUICK))
    assert (
        f"{n} of {n} runs were restored from the store of finished runs (`{store}`"
        in (out2 / "report.md").read_text()
    )


def _work_folder(work, weights=b"weights-1", rows=("a.jpg",), written="2026-01-01"):
    """A work folder with a grounding checkpoint and a curriculum manifest set, as run leaves it:
    the manifest rows' image paths are absolute, under ``work``."""
    start = work / "ws" / "runs" / GROUNDING_RUN / "model"
    start.mkdir(parents=True, exist_ok=True)
    (start / "config.json").write_text("{}")
    (start / "model.safetensors").write_bytes(weights)
    plans = work / "manifests" / "curriculum"
    plans.mkdir(parents=True, exist_ok=True)
    paths = [str(work.resolve() / "data" / r) for r in rows]
    pl.DataFrame({"sample_id": list(range(len(rows))), "image_path": paths}).write_parquet(
        plans / "stage1.parquet"
    )
    stage = {"file": "stage1.parquet", "rows": len(rows), "sha256": f"hash-of-{written}"}
    source = {
        "score_runs": [{"model": str(work.resolve() / "ws" / "runs" / "grounding"), "started_at": written}]
    }
    plan = {"stages": [stage], "created_at": written, "source": source}
    (plans / "plan.json").write_text(json.dumps(plan))


def test_a_job_is_keyed_by_its_start_data_and_config(tmp_path):
    """A finished job is reused only while its starting model, its manifests and its settings are
    the same: another base model's weights, a retiered manifest or another lr rerun it; more seeds
    (which add jobs), a plan's new write time and a work folder elsewhere (a clone's, restoring
    from the store) do not."""
    from dataclasses import replace

    from pipelines.reproduce.run import job_key

    work = tmp_path / "work"
    _work_folder(work)
    job = next(j for j in jobs(QUICK) if j.name == "curriculum-s0")
    key = job_key(work, QUICK, job)
    assert job_key(work, replace(QUICK, seeds=(0, 1), main_seeds=(0, 1, 2)), job) == key
    _work_folder(work, written="2026-02-02")
    assert job_key(work, QUICK, job) == key
    _work_folder(tmp_path / "elsewhere" / "work")
    assert job_key(tmp_path / "elsewhere" / "work", QUICK, job) == key
    assert job_key(work, replace(QUICK, lr=1e-3), job) != key
    _work_folder(work, rows=("a.jpg", "b.jpg"))
    key2 = job_key(work, QUICK, job)
    assert key2 != key
    _work_folder(work, weights=b"weights-2", rows=("a.jpg", "b.jpg"))
    assert job_key(work, QUICK, job) not in (key, key2)
    other = next(j for j in jobs(QUICK) if j.name == "random-s0")
    assert job_key(work, QUICK, other) != job_key(work, QUICK, job)


def test_gains_per_held_out_factor_are_measured_from_the_start(tmp_path):
    """Issue 33 item 5: each method's gain over the grounding checkpoint on the driving test
    samples with a factor the start never saw (fog, a class name outside COCO's) and without."""
    import duckdb
    import polars as pl

    from pipelines.reproduce.metrics import held_out_gains

    ids = [f"d{i}" for i in range(8)]
    cats = ["car", "car", "pedestrian", "pedestrian"] * 2  # car is COCO's, pedestrian is not
    fog = [0.0, 0.5] * 4
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir(parents=True)
    con = duckdb.connect(str(ws.db_path))
    con.execute(
        "CREATE TABLE samples AS SELECT * FROM (VALUES "
        + ", ".join(f"('{s}', '{c}')" for s, c in zip(ids, cats, strict=True))
        + ") t(sample_id, category)"
    )
    con.close()
    truth = pl.DataFrame({"sample_id": ids, "fog": fog})

    def eval_file(name, ious):
        rows = [
            {"sample_id": s, "dataset": "coda", "split": "test", "task": "ground", "iou": v, "ok": True}
            for s, v in zip(ids, ious, strict=True)
        ] + [{"sample_id": "r0", "dataset": "refcoco", "split": "val", "task": "rec", "iou": 1.0, "ok": True}]
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"samples": rows}))
        return {"job": {"name": name}, "evals": {"test": str(path)}}

    start = [0.2] * 8
    # curriculum gains 0.3 on pedestrians only, in both seeds; random gains 0.1 everywhere
    lift = [0.0 if c == "car" else 0.3 for c in cats]
    results = {
        "grounding": eval_file("grounding", start),
        "curriculum-s0": eval_file("curriculum-s0", [a + b for a, b in zip(start, lift, strict=True)]),
        "curriculum-s1": eval_file("curriculum-s1", [a + b for a, b in zip(start, lift, strict=True)]),
        "random-s0": eval_file("random-s0", [a + 0.1 for a in start]),
        "easy-only-s0": {"error": "boom"},
    }
    got = held_out_gains(ws, truth, results, ("curriculum", "random", "easy-only"), "grounding")
    cls = got["class name outside COCO's"]
    assert cls["curriculum"]["unseen"] == pytest.approx((0.3, 0.0, 4)) and cls["curriculum"]["seen"][
        :1
    ] == pytest.approx((0.0,))
    assert got["fog"]["curriculum"]["unseen"][0] == pytest.approx(0.15)  # half the foggy ones are pedestrians
    assert got["fog"]["random"]["seen"][0] == pytest.approx(0.1) and got["fog"]["random"]["seen"][1] == 0.0
    assert got["fog"]["easy-only"]["unseen"][0] is None  # no finished run
    assert held_out_gains(ws, truth, {}, ("curriculum",), "grounding") == {}


def test_the_report_gives_the_scorers_temperature_not_the_compared_runs():
    # the gate may choose another sampling temperature for the compared runs; the scorer's G answers
    # stay at curate score's (run.SCORE_TEMPERATURE)
    from pipelines.reproduce import report
    from pipelines.reproduce.run import SCORE_TEMPERATURE

    md: list[str] = []
    val = {
        "n": 10,
        "model_iou_mean": 0.3,
        "share_ever_right": 0.5,
        "share_all_below_0_1": 0.1,
        "filtered": {},
    }
    report._scorer(md, {"score_samples": 8, "temperature": 0.7}, val, SCORE_TEMPERATURE)
    assert "(temperature 1)" in md[1] and "0.7" not in md[1]
