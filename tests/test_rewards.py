"""The answer parser, IoU and rewards shared by scoring, GRPO and evaluation."""

from __future__ import annotations

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from core.rewards import (
    MAX_ANSWER_CHARS,
    Parsed,
    format_reward,
    iou_matrix,
    iou_reward,
    match_iou,
    no_signal,
    parse_answer,
    sanitize,
    score_answer,
    total_reward,
)
from train.losses import group_advantages

# ---------------------------------------------------------------------------- parse_answer: accepted forms

B1 = [10.0, 20.0, 30.0, 40.0]
B2 = [50.0, 60.0, 70.0, 80.0]

ACCEPTED = [
    # bare lists, numbers as VLMs write them
    ("[10, 20, 30, 40]", [B1], [None]),
    ("[ -1.5 ,2e1,  3.25 , 40.0 ]", [[-1.5, 20.0, 3.25, 40.0]], [None]),
    ("[[10, 20, 30, 40], [50, 60, 70, 80]]", [B1, B2], [None, None]),
    ("The car is at [10, 20, 30, 40] in the image.", [B1], [None]),
    ("Box 1: [10,20,30,40], Box 2: [50,60,70,80]", [B1, B2], [None, None]),
    ("[Note] the answer: [10, 20, 30, 40]", [B1], [None]),
    # Qwen2.5-VL grounding JSON, with and without fences
    ('{"bbox_2d": [10, 20, 30, 40], "label": "car"}', [B1], ["car"]),
    (
        '```json\n[\n\t{"bbox_2d": [10, 20, 30, 40], "label": "car"},\n'
        '\t{"bbox_2d": [50, 60, 70, 80], "label": "traffic cone"}\n]\n```',
        [B1, B2],
        ["car", "traffic cone"],
    ),
    ('Sure! ```json\n[{"label": "bus", "bbox": [10, 20, 30, 40]}]\n``` Done.', [B1], ["bus"]),
    ('{"label": "car", "boxes": [[10, 20, 30, 40], [50, 60, 70, 80]]}', [B1, B2], ["car", "car"]),
    ('{"bbox_2d": [10, 20, 30, 40], "point_2d": [1, 2], "label": "car"}', [B1], ["car"]),
    # InternVL
    ("<ref>car</ref><box>[[10, 20, 30, 40]]</box>", [B1], ["car"]),
    ("<ref>cars</ref><box>[[10, 20, 30, 40], [50, 60, 70, 80]]</box>", [B1, B2], ["cars", "cars"]),
    (
        "There is a <ref>car</ref><box>[[10,20,30,40]]</box> and a <ref> bus </ref><box>[[50,60,70,80]]</box>.",
        [B1, B2],
        ["car", "bus"],
    ),
    ("<box>[[10, 20, 30, 40]]</box>", [B1], [None]),
    ("<ref>car</ref><box>(10,20),(30,40)</box>", [B1], ["car"]),  # Qwen-VL point pairs
    ("<box>10, 20, 30, 40</box>", [B1], [None]),
    # VLM-R1
    ("<answer>[10, 20, 30, 40]</answer>", [B1], [None]),
    (
        "<think>The car on the left, maybe [0, 0, 5, 5]? No.</think>\n<answer>"
        '```json\n[{"bbox_2d": [10, 20, 30, 40], "label": "car"}]\n```</answer>',
        [B1],
        ["car"],
    ),
    ("<think>hmm</think><answer>[10, 20, 30, 40]", [B1], [None]),  # closing tag forgotten
    # cut off: the complete boxes count, the partial one does not
    ("[[10, 20, 30, 40], [50, 60, 7", [B1], [None]),
    ('[{"bbox_2d": [10, 20, 30, 40], "label": "car"}, {"bbox_2d": [50, 6', [B1], ["car"]),
    (
        '[{"bbox_2d": [10, 20, 30, 40], "label": "car"}, {"bbox_2d": [50, 60, 70, 80], "lab',
        [B1, B2],
        ["car", None],
    ),
    ("<ref>car</ref><box>[[10, 20, 30, 40], [50, 60", [B1], ["car"]),
    ("{'bbox': [10, 20, 30, 40], 'label': 'car'}", [B1], [None]),  # Python quotes: box kept, label not
]


@pytest.mark.parametrize("text, boxes, labels", ACCEPTED, ids=[a[0][:40] for a in ACCEPTED])
def test_accepted_forms(text, boxes, labels):
    p = parse_answer(text)
    assert p.ok and p.reason is None
    assert p.boxes.dtype == np.float64 and p.boxes.shape == (len(boxes), 4)
    assert p.boxes.tolist() == boxes
    assert p.labels == labels


# ---------------------------------------------------------------------------- parse_answer: failures

REJECTED = [
    ("", "no_box"),
    ("I cannot see any car.", "no_box"),
    ("[]", "no_box"),
    ('{"answer": "none"}', "no_box"),
    ("[10, 20, 30]", "bad_arity"),
    ("[10, 20, 30, 40, 50]", "bad_arity"),
    ("[[10, 20, 30, 40], [50, 60, 70]]", "bad_arity"),  # one bad box fails the answer
    ('{"point_2d": [10, 20]}', "bad_arity"),
    ("[10, 20, inf, 40]", "nan"),
    ("[NaN, 20, 30, 40]", "nan"),
    ("[10, 20, -Infinity, 40]", "nan"),
    ("[1e999, 20, 30, 40]", "nan"),
    ("[" + "9" * 400 + ", 20, 30, 40]", "nan"),  # an int no float holds
    ("<box>[[10, 20, nan, 40]]</box>", "nan"),
    ("[30, 20, 10, 40]", "reversed"),
    ("[10, 40, 30, 20]", "reversed"),
    ("[10, 20, 10, 40]", "reversed"),  # degenerate
    ("[10, 20, x, 40]", "malformed"),
    ("[x1, y1, x2, y2]", "malformed"),
    ('[10, 20, "30", 40]', "malformed"),
    ("[true, 20, 30, 40]", "malformed"),
    ('{"bbox_2d": "10,20,30,40"}', "malformed"),
    ("[10, 20, 30, 40", "truncated"),  # the 40 might have been 400
    ("<think>the car is at [10, 20, 30, 40] so", "truncated"),
    ("<answer>[[10, 20, 3", "truncated"),
    ("[" * 3000, "truncated"),  # deep nesting: no recursion error
    ("<think>[10, 20, 30, 40]</think><answer>no idea</answer>", "no_box"),  # think is never the answer
    ("<answer></answer>[10, 20, 30, 40]", "no_box"),  # only the answer tag is read
    ("<ref>car</ref><box>nothing</box>", "no_box"),
]


@pytest.mark.parametrize("text, reason", REJECTED, ids=[r[0][:40] for r in REJECTED])
def test_rejected_forms(text, reason):
    p = parse_answer(text)
    assert not p.ok
    assert p.reason == reason
    assert p.boxes.shape == (0, 4) and p.labels == []


@pytest.mark.parametrize("bad", [None, 42, b"[1, 2, 3, 4]", ["[1, 2, 3, 4]"]])
def test_non_text_is_not_ok(bad):
    p = parse_answer(bad)
    assert not p.ok and p.reason == "not_text"


def test_answer_region_is_capped_but_thinking_does_not_use_the_budget():
    assert not parse_answer(" " * MAX_ANSWER_CHARS + "[10, 20, 30, 40]").ok
    p = parse_answer("<think>" + "x" * 20_000 + "</think><answer>[10, 20, 30, 40]</answer>")
    assert p.ok and p.boxes.tolist() == [B1]


def test_parse_is_fast_on_adversarial_input():
    import time

    texts = [
        "[" * 4000,
        "[1," * 1333,
        "<ref>" * 800 + "<box>",
        '{"a' * 2000,
        "(" * 4000,
        "<box>" + "(1," * 1300,
    ]
    t0 = time.perf_counter()
    for t in texts:
        for _ in range(20):
            parse_answer(t)
    assert time.perf_counter() - t0 < 2.0  # ~5 ms per call at worst here; quadratic would be seconds


# ---------------------------------------------------------------------------- sanitize


def test_sanitize_clips_to_the_image():
    clean, reason = sanitize(np.array([[-10.0, 5.0, 100.0, 60.0], [10.0, 10.0, 20.0, 20.0]]), 90, 50)
    assert reason is None
    assert clean.tolist() == [[0.0, 5.0, 90.0, 50.0], [10.0, 10.0, 20.0, 20.0]]


@pytest.mark.parametrize(
    "box, reason",
    [
        ([0, 0, np.nan, 10], "nan"),
        ([0, 0, np.inf, 10], "nan"),
        ([50, 0, 40, 10], "reversed"),
        ([0, 10, 10, 10], "reversed"),
        ([0, 0, 201, 10], "absurd"),  # beyond 2 x width (100)
        ([0, -51, 10, 10], "absurd"),  # below -1 x height (50)
        ([-60, 0, 40, 10], "absurd"),  # 40% inside
        ([60, 0, 160, 10], "absurd"),  # 40% inside
        ([-50, 0, 50, 10], None),  # exactly half inside is kept
        ([0, 0, 200, 50], None),  # 2 x width is the limit, and half inside
    ],
)
def test_sanitize_rules(box, reason):
    clean, got = sanitize(np.array([box], dtype=np.float64), 100, 50)
    assert got == reason
    if reason is None:
        assert clean.shape == (1, 4) and clean.min() >= 0 and clean[0, 2] <= 100 and clean[0, 3] <= 50
    else:
        assert clean.shape == (0, 4)


def test_sanitize_one_bad_box_fails_the_answer():
    clean, reason = sanitize(np.array([[0, 0, 10, 10], [0, 0, 10, np.nan]]), 100, 100)
    assert reason == "nan" and clean.shape == (0, 4)


@pytest.mark.parametrize(
    "boxes, w, h, reason",
    [
        (np.zeros((0, 4)), 100, 100, "no_box"),
        (np.zeros((2, 3)), 100, 100, "bad_arity"),
        (np.array([[0, 0, 1, 1]]), 0, 100, "bad_image_size"),
        (np.array([[0, 0, 1, 1]]), 100, float("nan"), "bad_image_size"),
    ],
)
def test_sanitize_bad_inputs(boxes, w, h, reason):
    assert sanitize(boxes, w, h)[1] == reason


# ---------------------------------------------------------------------------- iou_matrix


def random_boxes(rng, n, degenerate=0.05):
    xy = rng.uniform(0, 80, size=(n, 2))
    wh = rng.uniform(0, 40, size=(n, 2))
    wh[rng.random(n) < degenerate] = 0.0  # zero-area boxes
    return np.concatenate([xy, xy + wh], axis=1)


def test_iou_matrix_matches_pycocotools():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 1200), random_boxes(rng, 300)
    a[:50] = np.round(a[:50])  # integer boxes, some sharing edges
    b[:50] = np.round(b[:50])
    ours = iou_matrix(a, b)
    xywh = lambda x: np.concatenate([x[:, :2], x[:, 2:] - x[:, :2]], axis=1)  # noqa: E731
    coco = mask_utils.iou(xywh(a), xywh(b), [0] * len(b))
    assert ours.shape == (1200, 300)
    assert (ours > 0).mean() > 0.1  # the test exercises overlap, not just zeros
    np.testing.assert_allclose(ours, coco, rtol=0, atol=1e-9)


def test_iou_matrix_edges():
    a = np.array([[0, 0, 10, 10]], dtype=np.float64)
    assert iou_matrix(a, a).tolist() == [[1.0]]
    assert iou_matrix(a, [[10, 0, 20, 10]]).tolist() == [[0.0]]  # touching edges: exclusive
    assert iou_matrix(a, [[5, 0, 15, 10]])[0, 0] == pytest.approx(50 / 150)
    assert iou_matrix(a, np.zeros((0, 4))).shape == (1, 0)
    assert iou_matrix(np.zeros((0, 4)), a).shape == (0, 1)
    weird = np.array([[0, 0, np.nan, 10], [0, 0, np.inf, np.inf], [5, 5, 5, 5], [10, 10, 0, 0]])
    m = iou_matrix(weird, np.vstack([a, weird]))
    assert np.isfinite(m).all() and m.min() >= 0 and m.max() <= 1
    assert m[:, 0].tolist() == [0.0, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------------------- match_iou


X = [0.0, 0.0, 10.0, 10.0]
Y = [20.0, 20.0, 30.0, 30.0]


def test_match_iou_hand_computed():
    gt = np.array([X, Y])
    assert match_iou(gt, gt) == 1.0
    assert match_iou(gt[::-1], gt) == 1.0  # order of the answer does not matter
    assert match_iou(np.array([X]), gt) == 0.5  # one box missed
    assert match_iou(np.array([X, Y, [50, 50, 60, 60]]), gt) == pytest.approx(2 / 3)  # an extra box costs
    assert match_iou(np.array([X, X]), np.array([X])) == 0.5  # a duplicate is an extra box
    assert match_iou(np.array([[5, 0, 15, 10]]), np.array([X])) == pytest.approx(1 / 3)
    assert match_iou(np.zeros((0, 4)), gt) == 0.0
    assert match_iou(gt, np.zeros((0, 4))) == 0.0
    assert match_iou(np.zeros((0, 4)), np.zeros((0, 4))) == 1.0


def test_match_iou_is_permutation_invariant():
    rng = np.random.default_rng(1)
    for _ in range(50):
        pred, gt = random_boxes(rng, rng.integers(1, 7)), random_boxes(rng, rng.integers(1, 7))
        base = match_iou(pred, gt)
        assert match_iou(pred[rng.permutation(len(pred))], gt[rng.permutation(len(gt))]) == pytest.approx(
            base
        )
        assert match_iou(gt, pred) == pytest.approx(base)


def test_hungarian_beats_greedy():
    # A overlaps X best (17/23), so greedy takes A->X and leaves B->Y (3/17);
    # A->Y (3/5) plus B->X (7/13) is the larger total.
    gx, gy = [0, 0, 10, 10], [4, 0, 14, 10]
    pa, pb = [1.5, 0, 11.5, 10], [-3, 0, 7, 10]
    m = iou_matrix(np.array([pa, pb]), np.array([gx, gy]))
    np.testing.assert_allclose(m, [[17 / 23, 3 / 5], [7 / 13, 3 / 17]])
    greedy = (17 / 23 + 3 / 17) / 2
    optimal = (3 / 5 + 7 / 13) / 2
    got = match_iou(np.array([pa, pb]), np.array([gx, gy]))
    assert got == pytest.approx(optimal) and got > greedy + 0.1


# ---------------------------------------------------------------------------- rewards


def test_reward_pieces():
    ok = Parsed(True, np.array([X]), [None], None)
    assert format_reward(ok, None) == 1.0
    assert format_reward(ok, "absurd") == 0.0
    assert format_reward(Parsed(False, np.zeros((0, 4)), [], "no_box"), None) == 0.0
    assert iou_reward(np.array([X]), np.array([X])) == 1.0
    assert total_reward(0.5, 1.0) == 1.5
    assert total_reward(0.5, 1.0, alpha=2.0, beta=0.5) == 1.5


def test_score_answer_end_to_end_with_model_coordinates():
    # An InternVL-style answer on a 0..1000 grid, image 2000 x 500.
    def to_pixels(b):
        return b * np.array([2.0, 0.5, 2.0, 0.5])

    gt = np.array([[200.0, 50.0, 400.0, 100.0], [1000.0, 250.0, 1200.0, 300.0]])
    text = "<ref>car</ref><box>[[100, 100, 200, 200], [500, 500, 600, 600]]</box>"
    s = score_answer(text, gt, 2000, 500, to_pixels)
    assert s.ok and s.reason is None
    assert s.boxes.tolist() == gt.tolist()
    assert (s.iou, s.format, s.reward) == (1.0, 1.0, 2.0)
    assert s.labels == ("car", "car")
    half = score_answer("[100, 100, 200, 200]", gt, 2000, 500, to_pixels, alpha=2.0, beta=0.5)
    assert (half.iou, half.format, half.reward) == (0.5, 1.0, 1.5)


@pytest.mark.parametrize(
    "text, to_pixels, reason",
    [
        ("nothing", None, "no_box"),
        ("[0, 0, 10, 10]", lambda b: b * 100, "absurd"),  # fine on the model grid, off the image in pixels
        ("[0, 0, 10, 10]", lambda b: b + np.inf, "nan"),
        ("[0, 0, 10, 10]", lambda b: 1 / 0, "convert_error"),
        ("[0, 0, 10, 10]", lambda b: b[:, :2], "convert_error"),
    ],
)
def test_score_answer_failures_score_zero(text, to_pixels, reason):
    s = score_answer(text, np.array([[0.0, 0.0, 10.0, 10.0]]), 100, 100, to_pixels)
    assert not s.ok and s.reason == reason
    assert (s.iou, s.format, s.reward) == (0.0, 0.0, 0.0)
    assert s.boxes.shape == (0, 4)


def test_unreadable_ground_truth_is_visible_not_a_crash():
    s = score_answer("[0, 0, 10, 10]", [[0, 0, 10]], 100, 100)
    assert s.ok and s.format == 1.0 and s.iou == 0.0 and s.reason == "bad_gt"


# ---------------------------------------------------------------------------- no signal: what GRPO sees

NO_SIGNAL_CASES = [
    # (IoUs, format rewards, alpha, beta, no signal?)
    ([0.6] * 8, [1.0] * 8, 1.0, 1.0, True),  # every answer alike
    ([0.0] * 8, [0.0] * 8, 1.0, 1.0, True),  # every answer unparsed
    ([0.9], [1.0], 1.0, 1.0, True),  # one answer: nothing to compare
    # issue 14's examples, which a variance threshold of 1e-3 on the IoUs called "no signal":
    (list(np.linspace(0.27, 0.33, 8)), [1.0] * 8, 1.0, 1.0, False),  # IoU variance 3.9e-4, advantages +-1.42
    ([0.0] * 8, [1.0] * 6 + [0.0] * 2, 1.0, 1.0, False),  # all IoU 0, 2 of 8 format failures
    ([0.0] * 8, [1.0] * 6 + [0.0] * 2, 1.0, 0.0, True),  # ... unless the trainer ignores format
    ([0.2, 0.4] * 4, [1.0] * 8, 0.0, 1.0, True),  # ... or IoU
]


@pytest.mark.parametrize("iou, fmt, alpha, beta, expected", NO_SIGNAL_CASES)
def test_no_signal_is_the_trainers_zero_spread(iou, fmt, alpha, beta, expected):
    import torch

    assert no_signal(iou, fmt, alpha, beta) is expected
    # the trainer's advantages of the same group, from its own reward: all 0 exactly when no signal
    rewards = torch.tensor([[total_reward(i, f, alpha, beta) for i, f in zip(iou, fmt, strict=True)]])
    adv, zero = group_advantages(rewards.float())
    assert bool(zero[0]) is expected
    assert bool((adv == 0).all()) is expected
