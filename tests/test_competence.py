"""pipelines.base_model.competence: the starting model's competence report (test splits, tertiles, G=8, unseen world)."""

from __future__ import annotations

import json

import pytest
from PIL import Image
from rich.console import Console

from core.models.backend import load_backend
from core.workspace import Workspace
from pipelines.base_model import competence
from pipelines.curation import convert_entries
from pipelines.reproduce import data as repro_data
from train.data import from_workspace


@pytest.fixture(scope="module")
def quick_ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("comp")
    entries = repro_data.write_benchmark(root / "data", 1, sizes=dict(repro_data.QUICK))
    ws = Workspace(root / "ws")
    list(convert_entries(ws, entries))
    return ws


def test_coverage_shares_count_groups_of_g_answers(quick_ws):
    ex = from_workspace(quick_ws, "coda", "train")[:12]
    fake = load_backend("fake:internvl")
    with competence.Progress(console=Console(quiet=True)) as progress:
        cov = competence.coverage(fake, ex, 8, 64, 0, progress)
    assert cov["n"] == len(ex) and cov["g"] == 8
    # the fake model is a noisy oracle: most groups hold a good answer, few hold only misses
    assert cov["share_any_iou_ge_0_5"] > 0.5
    # "some answer >= 0.5" and "every answer < 0.1" exclude each other
    assert cov["share_any_iou_ge_0_5"] + cov["share_all_iou_lt_0_1"] <= 1.0


@pytest.mark.slow
def test_report_covers_every_test_split_tertile_and_the_unseen_world(tmp_path):
    # a fixed draw of 6 samples per split (the unseen world's splits hold hundreds)
    res = competence.run(
        "tiny", tmp_path, train_limit=8, world_seed=5, quick=True, console=Console(quiet=True), per_split=6
    )
    ws = Workspace(tmp_path / "bench-quick" / "ws")
    with ws.connect(read_only=True) as con:
        sql = "SELECT count(*) FROM samples WHERE dataset = 'coda' AND split = 'test'"
        n_coda = con.sql(sql).fetchall()[0][0]
    assert res["test"]["coda/test"]["n"] == min(6, n_coda) and res["per_split"] == 6
    assert set(res["tertile"]) == {"refer", "driving"}
    assert set(res["tertile"]["driving"]) == set(repro_data.BUCKETS)
    tert = sum(res["tertile"]["driving"][b]["n"] for b in repro_data.BUCKETS)
    assert tert == res["family"]["driving"]["n"]  # every test sample falls in one tertile
    assert res["train_g8"]["n"] == 8
    assert res["unseen_world"]["seed"] == 5 and res["unseen_world"]["driving"]["n"] > 0
    md = competence.markdown(res)
    assert "latent tertile" in md and "coda/test" in md and "Unseen sample world (seed 5)" in md


def test_curve_png_from_a_build_record(tmp_path):
    curve = [
        {"step": s, "heldout_rec_miou": 0.1 * i, "train_rec_miou": 0.12 * i, "heldout_ground_miou": 0.05 * i,
         "train_ground_miou": 0.06 * i, "loss_ema": 2.0 / (i + 1)}
        for i, s in enumerate((100, 200, 300))
    ]  # fmt: skip
    (tmp_path / "build.json").write_text(json.dumps({"curve": curve}))
    png = competence.plot_curve(tmp_path / "build.json", tmp_path / "curve.png")
    assert png is not None and Image.open(png).size[0] > 500
    # recipe probes beside the build draw a third panel
    levers = {
        "a": [{"step": 100, "heldout_coord_err": 90.0}],
        "b": [{"step": 100, "heldout_coord_err": 80.0}],
    }
    (tmp_path / "levers.json").write_text(json.dumps({"curve": curve, "levers": levers}))
    wide = competence.plot_curve(tmp_path / "levers.json", tmp_path / "levers.png")
    assert Image.open(wide).size[0] > Image.open(png).size[0]
    (tmp_path / "empty.json").write_text(json.dumps({"curve": []}))
    assert competence.plot_curve(tmp_path / "empty.json", tmp_path / "none.png") is None


def test_probe_panel_draws_the_build_once_and_to_its_last_step():
    # a build continued past an earlier segment that was recorded as a probe: the probe panel draws
    # the other probes, then the whole build (to its last point) once, not the stale segment copy
    curve = [{"step": s, "heldout_coord_err": 100.0 - s / 100, "heldout_coord_err_shuffled": 110.0}
             for s in (400, 800, 1200, 1600)]  # fmt: skip
    record = {
        "curve": curve,
        "best": {"step": 1200},
        "levers": {
            "first segment": curve[:2],
            "a probe": [{"step": 400, "heldout_coord_err": 150.0}, {"step": 800, "greedy only": 1}],
            "greedy only": [{"step": 400}],
        },
    }
    series = competence.probe_series(record)
    assert [(name, len(pts), is_build) for name, pts, is_build in series] == [
        ("a probe", 1, False),
        ("this build, 1,600 steps (kept: step 1,200)", 4, True),
    ]
    assert competence.probe_series({"curve": curve}) == []  # no probes: no third panel
