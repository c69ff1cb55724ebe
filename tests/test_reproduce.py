"""The reproduction benchmark (pipelines/repro_data.py), its statistics and the quick end-to-end run."""

from __future__ import annotations

import json
from itertools import product
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from curate.workspace import Workspace
from pipelines import repro_data
from pipelines.repro_report import auroc, mean_std, split_metrics
from pipelines.reproduce import QUICK, Job, _convert, jobs

# every method of the comparison, seed 0 (the quick run's one seed)
METHOD_RUNS = ("sft-s0", "curriculum-s0", "random-s0", "easy-only-s0", "hard-only-s0", "full-s0", "oracle-s0")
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
    want = {"coda/train", "coda/val", "coda/test", "bdd100k/train", "bdd100k/val", "bdd100k/test",
            "refcoco/train", "refcoco/val", "refcocog/train"}  # fmt: skip
    assert want <= {h[0] for h in have}
    for c in counts.values():  # nothing lost in conversion
        for k in c.values():
            assert k["in"] == k["out"] + k["rejected"]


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
        }  # fmt: skip
    )
    truth = pl.DataFrame({"sample_id": ["a", "b", "c", "d"], "bucket": ["easy", "hard", "hard", "easy"]})
    m = split_metrics(samples, truth)
    assert m["coda/test"]["acc50"] == 1.0 and m["coda/test"]["miou"] == pytest.approx(0.4)
    assert m["driving"]["n"] == 3 and m["driving"]["acc50"] == 0.5
    assert m["driving/hard"]["miou"] == pytest.approx(0.3) and m["driving/easy"]["n"] == 1
    assert m["refcoco/val"]["acc50"] == 1.0


def test_jobs_cover_methods_seeds_and_sweeps():
    js = jobs(QUICK)
    names = {j.name for j in js}
    assert set(METHOD_RUNS) <= names
    sweeps = [j for j in js if j.name.startswith("sweep-")]
    # 4 knobs x 3 values, the default value of each shared with curriculum-s0
    assert len(sweeps) == 8 and all(j.evals == ("val",) for j in sweeps)
    stage_jobs = [j for j in sweeps if "stages" in j.name]
    assert {j.plan for j in stage_jobs} == {"curriculum-stages2", "curriculum-stages6"}
    assert all(isinstance(j, Job) for j in js)


@pytest.mark.slow
def test_quick_reproduction_runs_and_the_report_is_complete(tmp_path):
    """`python -m pipelines.reproduce --quick` end to end (what CI runs): every table filled."""
    from rich.console import Console

    from pipelines.reproduce import reproduce

    work, out = tmp_path / "work", tmp_path / "results"
    rc = reproduce(QUICK, work, out, 2, Console(file=open(tmp_path / "log.txt", "w")))
    assert rc == 0, (tmp_path / "log.txt").read_text()[-2000:]
    report = (out / "report.md").read_text()
    for heading in ("## Claim (a)", "## Claim (b)", "## Claim (c)", "### learning rate", "### IoU reward weight",
                    "### KL coefficient", "### curriculum stages"):  # fmt: skip
        assert heading in report
    assert "missing" not in report and "Failed runs" not in report
    assert "QUICK MODE" in report
    for png in ("curves.png", "sweeps.png"):
        assert (out / png).stat().st_size > 10_000
    res = json.loads((out / "results.json").read_text())
    assert not res["failed"]
    assert {"sft-s0", "curriculum-s0", "sweep-lr-5e-05"} <= set(res["runs"])
    for meth in METHOD_RUNS:
        t = res["runs"][meth]["test"]
        assert {"coda/test", "bdd100k/test", "refcoco/val", "driving/easy"} <= set(t)
    assert res["validity"]["rows"][0]["spearman_latent"] is not None
    for csv in ("claim_a", "claim_b", "claim_c", "claim_c_scorers", "sweep_lr", "sweep_beta"):
        assert pl.read_csv(out / "tables" / f"{csv}.csv").height >= 2
    # a rerun resumes: every job is found done, nothing retrains
    mtime = (work / "jobs" / "sft-s0.json").stat().st_mtime
    assert reproduce(QUICK, work, out, 2, Console(file=open(tmp_path / "log2.txt", "w"))) == 0
    assert (work / "jobs" / "sft-s0.json").stat().st_mtime == mtime
    assert isinstance(Path(out / "report.md").read_text(), str)
