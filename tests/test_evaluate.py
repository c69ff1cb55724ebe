"""`train eval` metrics: Acc@0.5, mean IoU, COCO AP and their breakdowns, checked against values
worked out by hand (and against pycocotools run the standard way)."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from core.models.adapters import get_adapter
from core.models.fake import FakeBackend
from core.models.protocol import Completion
from train.data import DataError, Example, from_workspace
from train.evaluate import EvalResult, conditions_from_workspace, evaluate, size_bucket

W, H = 640, 480


def ex(sid, boxes, task="rec", dataset="coda", category="car", prompt=None) -> Example:
    return Example(
        sample_id=sid,
        dataset=dataset,
        split="val",
        task=task,
        image_path=f"/nowhere/{sid}.jpg",
        width=W,
        height=H,
        prompt_text=prompt or (category if task == "ground" else f"the {category}"),
        category=category,
        boxes=[list(map(float, b)) for b in boxes],
        tier="none",
        s_diff=0.0,
        stage=0,
        weight=1.0,
    )


def answer(*boxes) -> str:
    return json.dumps([{"bbox_2d": list(b), "label": "x"} for b in boxes])


class Scripted:
    """A backend that answers each sample with a chosen text and mean log-prob (generic adapter:
    JSON in original pixels, so the real parser and mapping run)."""

    name = "scripted"
    fingerprint = "0123456789abcdef" * 4
    prompt_version = "test"

    def __init__(self, answers: dict[str, tuple[str, float]]):
        self.answers = answers
        self.adapter = get_adapter("generic")
        self.calls = []

    def sample(self, requests, n_samples, gen):
        self.calls.append((len(requests), n_samples, gen.temperature))
        out = []
        for r in requests:
            text, lp = self.answers[r.key]
            out.append([Completion.of(text, [1, 2, 3], [lp] * 3, r.size)] * n_samples)
        return out


def run(examples, answers, **kw):
    return evaluate(Scripted(answers), examples, image_loader=lambda p: None, **kw)


BOX = (100, 100, 200, 200)


# ----------------------------------------------------------------------------------------------
# rec: Acc@0.5 and mean IoU
def test_rec_accuracy_and_mean_iou_are_exact():
    examples = [ex(f"r{i}", [BOX]) for i in range(4)]
    answers = {
        "r0": (answer(BOX), -0.1),  # IoU 1
        "r1": (answer((100, 100, 200, 162.5)), -0.1),  # IoU 0.625: a hit
        "r2": (answer((100, 100, 200, 125)), -0.1),  # IoU 0.25: a miss
        "r3": ("no idea", -2.0),  # unparseable: IoU 0, not well formed
    }
    backend = Scripted(answers)
    res = evaluate(backend, examples, batch_size=3, image_loader=lambda p: None)
    assert backend.calls == [(3, 1, 0.0), (1, 1, 0.0)]  # greedy, one answer each, batched
    o = res.overall
    assert (o.n, o.n_rec, o.n_ground) == (4, 4, 0)
    assert o.acc50 == pytest.approx(0.5)
    assert o.miou == pytest.approx((1 + 0.625 + 0.25 + 0) / 4)
    assert o.format_rate == pytest.approx(0.75)
    assert o.ap is None and o.ap50 is None  # AP is for ground samples only
    by_id = {s.sample_id: s for s in res.samples}
    assert by_id["r3"].ok is False and by_id["r3"].reason == "no_box"
    assert by_id["r1"].iou == pytest.approx(0.625)


def test_extra_box_costs_like_the_reward():
    # match_iou divides by max(#pred, #gt): a right box plus a wrong one is IoU 0.5, still a hit.
    res = run([ex("a", [BOX])], {"a": (answer(BOX, (400, 300, 450, 350)), -0.1)})
    assert res.overall.miou == pytest.approx(0.5)
    assert res.overall.acc50 == 1.0


def test_out_of_image_answer_is_clipped_or_rejected_by_sanitize():
    examples = [ex("clip", [(600, 400, 640, 480)]), ex("absurd", [BOX])]
    answers = {
        "clip": (answer((600, 400, 660, 480)), -0.1),  # 2/3 inside: clipped to the image, IoU 1
        "absurd": (answer((5000, 5000, 6000, 6000)), -0.1),  # far outside: not a valid answer
    }
    res = run(examples, answers)
    by_id = {s.sample_id: s for s in res.samples}
    assert by_id["clip"].ok and by_id["clip"].iou == pytest.approx(1.0)
    assert by_id["clip"].boxes == [[600.0, 400.0, 640.0, 480.0]]
    assert not by_id["absurd"].ok and by_id["absurd"].reason == "absurd"
    assert res.overall.format_rate == 0.5


# ----------------------------------------------------------------------------------------------
# ground: COCO AP
def test_perfect_detector_has_ap_one():
    examples = [
        ex("g0", [BOX, (300, 300, 400, 420)], task="ground"),
        ex("g1", [(10, 10, 60, 40)], task="ground", category="pedestrian"),
    ]
    answers = {"g0": (answer(BOX, (300, 300, 400, 420)), -0.2), "g1": (answer((10, 10, 60, 40)), -0.3)}
    res = run(examples, answers)
    assert res.overall.ap == pytest.approx(1.0)
    assert res.overall.ap50 == pytest.approx(1.0)
    assert res.overall.miou == pytest.approx(1.0)
    assert res.overall.acc50 is None  # Acc@0.5 is for rec samples only


@pytest.mark.parametrize(
    ("right_lp", "wrong_lp", "expected"),
    [
        # The right box ranks first: precision 1 up to recall 0.5, then nothing; 51 of COCO's 101
        # recall points (0.00 ... 0.50) have precision 1.
        (-0.1, -1.0, 51 / 101),
        # The wrong box ranks first: the best precision at recall <= 0.5 is 1/2.
        (-1.0, -0.1, 0.5 * 51 / 101),
    ],
)
def test_half_wrong_detector_ap_depends_on_the_answer_scores(right_lp, wrong_lp, expected):
    examples = [ex("right", [BOX], task="ground"), ex("wrong", [BOX], task="ground")]
    answers = {"right": (answer(BOX), right_lp), "wrong": (answer((400, 300, 500, 400)), wrong_lp)}
    res = run(examples, answers)
    assert res.overall.ap == pytest.approx(expected)
    assert res.overall.ap50 == pytest.approx(expected)  # no partial overlaps: same at every threshold
    assert res.overall.miou == pytest.approx(0.5)


def test_ap_averages_over_iou_thresholds():
    # IoU 0.625 matches at thresholds 0.50, 0.55, 0.60 out of ten: AP 0.3, AP50 1.
    res = run([ex("g", [BOX], task="ground")], {"g": (answer((100, 100, 200, 162.5)), -0.1)})
    assert res.overall.ap == pytest.approx(0.3)
    assert res.overall.ap50 == pytest.approx(1.0)


def _coco_ap(examples, res) -> float:
    """pycocotools the standard way (loadRes, default params, summarize) on the same data."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    cats = sorted({e.category for e in examples})
    cid = {c: i + 1 for i, c in enumerate(cats)}
    gt = {"images": [], "annotations": [], "categories": [{"id": i, "name": c} for c, i in cid.items()]}
    dts = []
    scores = {s.sample_id: s for s in res.samples}
    for n, e in enumerate(examples, start=1):
        gt["images"].append({"id": n, "width": W, "height": H})
        for x1, y1, x2, y2 in e.boxes:
            gt["annotations"].append(
                {
                    "id": len(gt["annotations"]) + 1,
                    "image_id": n,
                    "category_id": cid[e.category],
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "area": (x2 - x1) * (y2 - y1),
                    "iscrowd": 0,
                }
            )
        s = scores[e.sample_id]
        for x1, y1, x2, y2 in s.boxes:
            dts.append(
                {
                    "image_id": n,
                    "category_id": cid[e.category],
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "score": s.score,
                }
            )
    with contextlib.redirect_stdout(io.StringIO()):
        g = COCO()
        g.dataset = gt
        g.createIndex()
        ev = COCOeval(g, g.loadRes(dts), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[0])


def _random_ground(seed: int, n: int = 24):
    rng = np.random.default_rng(seed)
    examples, answers = [], {}
    for i in range(n):
        k = int(rng.integers(1, 4))
        xy = rng.uniform(0, 400, (k, 2))
        gt = np.concatenate([xy, xy + rng.uniform(20, 200, (k, 2))], 1)
        cat = ["car", "pedestrian", "cone"][i % 3]
        e = ex(
            f"s{i:02d}", gt.round(1).tolist(), task="ground", category=cat, dataset=["coda", "bdd100k"][i % 2]
        )
        examples.append(e)
        pred = gt + rng.normal(0, 15, gt.shape)
        pred = pred[: int(rng.integers(0, k + 1))] if rng.random() < 0.4 else pred
        answers[e.sample_id] = (
            answer(*pred.round(1).tolist()) if len(pred) else "none",
            -float(rng.uniform(0.05, 2)),
        )
    return examples, answers


def test_ap_of_every_group_matches_pycocotools_on_that_subset():
    examples, answers = _random_ground(7)
    res = run(examples, answers)
    assert 0 < res.overall.ap < 1
    assert res.overall.ap == pytest.approx(_coco_ap(examples, res), abs=1e-12)
    for dim, key in (("category", "category"), ("dataset", "dataset")):
        for group, m in res.breakdown[dim].items():
            subset = [e for e in examples if getattr(e, key) == group]
            assert m.ap == pytest.approx(_coco_ap(subset, res), abs=1e-12), (dim, group)


# ----------------------------------------------------------------------------------------------
# breakdowns
def test_breakdown_keys_and_group_counts():
    examples = [
        ex("a", [(0, 0, 20, 20)], dataset="refcoco", category="person"),  # 400 px^2: small
        ex("b", [(0, 0, 50, 50)], dataset="refcoco", category="car"),  # 2500: medium
        ex("c", [(0, 0, 100, 100)], dataset="coda", category="car"),  # 10000: large
        # ground: mean target area (400 + 14400) / 2 = 7400 < 96^2: medium
        ex("d", [(0, 0, 20, 20), (100, 100, 220, 220)], task="ground", dataset="coda", category="car"),
    ]
    answers = {e.sample_id: (answer(*e.boxes), -0.1) for e in examples}
    res = run(examples, answers, conditions={"c": "night", "d": "night", "b": "day"})
    assert list(res.breakdown) == ["task", "dataset", "category", "condition", "size"]
    assert list(res.breakdown["task"]) == ["rec", "ground"]
    assert list(res.breakdown["size"]) == ["small", "medium", "large"]
    assert {k: m.n for k, m in res.breakdown["size"].items()} == {"small": 1, "medium": 2, "large": 1}
    assert {k: m.n for k, m in res.breakdown["condition"].items()} == {"day": 1, "night": 2, "unknown": 1}
    assert list(res.breakdown["condition"])[-1] == "unknown"  # unknowns sort last
    assert {k: m.n for k, m in res.breakdown["dataset"].items()} == {"coda": 2, "refcoco": 2}
    car = res.breakdown["category"]["car"]
    assert (car.n, car.n_rec, car.n_ground) == (3, 2, 1)
    assert car.ap == pytest.approx(1.0) and car.acc50 == 1.0
    assert res.breakdown["category"]["person"].ap is None
    assert res.breakdown["task"]["ground"].acc50 is None


def test_size_bucket_thresholds_are_cocos():
    assert size_bucket(32**2 - 1) == "small"
    assert size_bucket(32**2) == "medium"
    assert size_bucket(96**2 - 1) == "medium"
    assert size_bucket(96**2) == "large"
    assert size_bucket(None) == "unknown"


# ----------------------------------------------------------------------------------------------
# output
def test_json_round_trip_and_markdown(tmp_path):
    examples, answers = _random_ground(3, n=6)
    examples.append(ex("rec1", [BOX], category="car|truck"))
    answers["rec1"] = ("garbage", -3.0)
    res = run(examples, answers, conditions={"s00": "fog"})
    path = res.to_json(tmp_path / "out" / "eval.json")
    assert sorted(p.name for p in path.parent.iterdir()) == ["eval.json"]  # no temp file left
    back = EvalResult.from_json(path)
    assert back == res
    doc = json.loads(path.read_text())
    assert doc["overall"]["n"] == 7 and doc["breakdown"]["condition"]["fog"]["n"] == 1

    md = res.to_markdown()
    lines = md.splitlines()
    assert "| by | group | n | Acc@0.5 | mean IoU | AP | AP50 | format |" in lines
    all_row = next(line for line in lines if line.startswith("| **all**"))
    o = res.overall
    assert all_row == (
        f"| **all** |  | 7 | 0.0 | {100 * o.miou:.1f} | {100 * o.ap:.1f} | {100 * o.ap50:.1f} | "
        f"{100 * o.format_rate:.1f} |"
    )
    assert any(line.startswith("| task | rec | 1 | 0.0 |") for line in lines)
    assert any("car\\|truck" in line for line in lines)  # a | in a name cannot break the table
    n_rows = sum(len(g) for g in res.breakdown.values()) + 1
    assert sum(1 for line in lines if line.startswith("| ") and "---" not in line) == n_rows + 1


def test_from_json_rejects_other_files(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"version": 99}')
    with pytest.raises(ValueError, match="x.json"):
        EvalResult.from_json(p)


# ----------------------------------------------------------------------------------------------
# bad output, bad input
class Garbage:
    name = "garbage"
    adapter = get_adapter("generic")

    def sample(self, requests, n_samples, gen):
        texts = [
            "",
            "[1, 2, 3",
            "<box>[[5, 6, x, 8]]</box>",
            "[nan, 1, 2, 3]",
            "\x00" * 100,
            "[[9, 9, 1, 1]]",
        ]
        return [[Completion.of(texts[i % len(texts)], [], [], r.size)] for i, r in enumerate(requests)]


def test_garbage_backend_scores_zero_without_raising():
    examples = [ex(f"r{i}", [BOX]) for i in range(4)] + [ex(f"g{i}", [BOX], task="ground") for i in range(3)]
    res = evaluate(Garbage(), examples, image_loader=lambda p: None)
    o = res.overall
    assert o.format_rate == 0.0 and o.acc50 == 0.0 and o.miou == 0.0
    assert o.ap == 0.0 and o.ap50 == 0.0  # targets and no detections: AP 0, not undefined
    assert all(s.score == 0.0 for s in res.samples)  # no tokens: NaN log-prob ranks last, not NaN
    assert res.to_markdown()


def test_no_examples_and_unreadable_images_fail_with_one_line(tmp_path):
    with pytest.raises(ValueError, match="nothing to evaluate"):
        evaluate(Garbage(), [])
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    e = ex("x", [BOX])
    e = Example(**{**e.__dict__, "image_path": str(bad)})
    with pytest.raises(DataError, match="bad.jpg: cannot read image"):
        evaluate(Garbage(), [e])


# ----------------------------------------------------------------------------------------------
# end to end on the embedded sample data
def test_fake_backend_on_sample_data_end_to_end(sample_workspace, tmp_path):
    examples = (
        from_workspace(sample_workspace, "coda", None)
        + from_workspace(sample_workspace, "refcoco", None)[:60]
    )
    conds = conditions_from_workspace(sample_workspace, [e.sample_id for e in examples])
    with sample_workspace.connect(read_only=True) as con:
        truth = dict(
            con.sql(
                "SELECT sample_id, condition FROM samples WHERE dataset IN ('coda', 'refcoco')"
            ).fetchall()
        )
    assert conds == {e.sample_id: truth[e.sample_id] for e in examples}

    res = evaluate(FakeBackend(family="internvl"), examples, batch_size=16, conditions=conds)
    o = res.overall
    assert o.n == len(examples) and o.n_rec + o.n_ground == o.n and o.n_ground > 0
    assert 0.5 < o.format_rate < 1  # the fake writes some malformed answers
    assert 0 < o.acc50 < 1 and 0 < o.miou < 1 and 0 < o.ap < 1 and o.ap <= o.ap50
    assert set(res.breakdown["dataset"]) == {"coda", "refcoco"}
    assert set(res.breakdown["condition"]) <= {"day", "night", "rain", "fog", "snow", "dusk", "unknown"}
    assert "night" in res.breakdown["condition"]
    assert sum(m.n for m in res.breakdown["size"].values()) == o.n
    # Well-formed answers agree with their scores: greedy decoding is deterministic.
    again = evaluate(FakeBackend(family="internvl"), examples, batch_size=5, conditions=conds)
    assert again.overall == o
    assert EvalResult.from_json(res.to_json(tmp_path / "e.json")) == res
    assert all(math.isfinite(s.score) and 0 <= s.score <= 1 for s in res.samples)


def test_conditions_for_unknown_ids_are_absent(sample_workspace):
    assert conditions_from_workspace(sample_workspace, ["no-such-sample"]) == {}
