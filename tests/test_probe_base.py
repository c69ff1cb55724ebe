"""pipelines.base_model.probe: the probes that tell a model reading the scene from one reading the text."""

from __future__ import annotations

import math

import pytest

from core.models.backend import EMBEDDED_BASE
from pipelines.base_model import probe as probe_base
from train.data import Example


def _ex(boxes, size=(1000, 1000)) -> Example:
    return Example(
        "s", "coda", "val", "rec", "a.jpg", size[0], size[1], "car", "car", boxes, "none", 0.0, 0, 1.0
    )


def test_prior_error_is_zero_when_every_box_is_the_same_and_grows_with_spread():
    same = [_ex([[100.0, 200.0, 300.0, 400.0]]) for _ in range(5)]
    assert probe_base.prior_error(same) == pytest.approx(0.0)
    # the same shape anywhere: x2 and y2 follow from x1 and y1, so only those two carry the error
    moved = [_ex([[x, 0.0, x + 100.0, 100.0]]) for x in (0.0, 100.0, 200.0, 300.0, 400.0)]
    assert probe_base.prior_error(moved) == pytest.approx(120 / 4)  # mean |x1 - 200| = 120, over 4 coords
    assert math.isnan(probe_base.prior_error([]))


@pytest.mark.slow
def test_probe_reports_each_part_on_the_committed_model(tmp_path):
    r = probe_base.probe(EMBEDDED_BASE, n=8, work=tmp_path, quick=True)
    for fam in ("rec", "ground"):
        assert all(math.isfinite(r[fam][k]) for k in ("coord_err", "coord_err_shuffled", "prior_err"))
    assert all(v > 0 for v in r["gradient_norm"].values())
    at = r["attention_on_target"]
    assert 0 < at["chance"] < 1 and len(at["heads"]) == 16 and 0 <= at["best"] <= 1
