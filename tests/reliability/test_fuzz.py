"""Model output fuzzing: arbitrary text, numbers and bytes into every parser and reward.

Properties (hypothesis): the answer parser, ``sanitize``, IoU, the reward of scoring and of GRPO
(``train.rollout.score_group`` with every model family's coordinate map), the difficulty summary, and
the untrusted-input readers (VLM-R1 answers, VOC XML, pickles) never raise on any input; rewards are
always finite and within [0, alpha + beta], IoU within [0, 1], S_diff within [0, 1].
"""

from __future__ import annotations

import json
import math
import pickle
from types import SimpleNamespace

import numpy as np
import polars as pl
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.difficulty import s_diff_frame
from core.models.adapters import get_adapter
from core.rewards import iou_matrix, match_iou, parse_answer, sanitize, score_answer
from curate.convert.cctsdb import ImageIndex, read_voc_file
from curate.convert.core import Collector
from curate.convert.vlmr1 import extract_expression, parse_box
from curate.safe_pickle import BadPickleError, UnsafePickleError, safe_loads
from train.rollout import score_group

# ----------------------------------------------------------------------------------------------
# the parser and the rewards (moved here from tests/test_rewards.py)

coord = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**30), 10**30)
nasty_alphabet = st.sampled_from(
    list('[]{}(),:." 0123456789-+eE.naifNIx\n')
    + [
        "<box>",
        "</box>",
        "<ref>",
        "</ref>",
        "<answer>",
        "</answer>",
        "<think>",
        "</think>",
        '"bbox_2d"',
        '"label"',
        "```json",
    ]
)
nasty_text = st.lists(nasty_alphabet, max_size=60).map("".join)


def write_boxes(boxes, form):
    if form == "list":
        return json.dumps(boxes[0]) if len(boxes) == 1 else json.dumps(boxes)
    if form == "qwen":
        return "```json\n" + json.dumps([{"bbox_2d": b, "label": "car"} for b in boxes]) + "\n```"
    if form == "internvl":
        return "<ref>car</ref><box>" + json.dumps(boxes) + "</box>"
    return "<think>ok</think><answer>" + json.dumps(boxes) + "</answer>"


@settings(max_examples=300, deadline=None)
@given(st.text() | nasty_text)
def test_parse_never_raises_on_any_text(text):
    p = parse_answer(text)
    assert isinstance(p.ok, bool)
    assert p.boxes.ndim == 2 and p.boxes.shape[1] == 4 and len(p.labels) == len(p.boxes)
    assert p.ok == (p.reason is None)
    if p.ok:
        assert np.isfinite(p.boxes).all() and (p.boxes[:, 2:] > p.boxes[:, :2]).all()


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.lists(coord, min_size=3, max_size=5), min_size=1, max_size=4),
    st.sampled_from(["list", "qwen", "internvl", "r1", "repr"]),
    st.floats(0, 3),
    st.floats(0, 3),
)
def test_score_is_finite_and_bounded_on_any_numbers(boxes, form, alpha, beta):
    if form == "repr":
        text = "[" + ", ".join("[" + ", ".join(repr(v) for v in b) + "]" for b in boxes) + "]"  # nan, inf
    else:
        try:
            text = write_boxes(boxes, form)
        except (OverflowError, ValueError):
            text = str(boxes)
    gt = np.array([[10.0, 10.0, 50.0, 50.0]])
    s = score_answer(text, gt, 100, 80, lambda b: b * 0.5, alpha=alpha, beta=beta)
    assert math.isfinite(s.reward) and 0.0 <= s.reward <= alpha + beta + 1e-12
    assert 0.0 <= s.iou <= 1.0 and s.format in (0.0, 1.0)
    if s.ok:
        assert s.boxes.min() >= 0 and (s.boxes[:, 2] <= 100).all() and (s.boxes[:, 3] <= 80).all()


finite = st.floats(-1e6, 1e6, allow_nan=False)


@st.composite
def valid_boxes(draw):
    n = draw(st.integers(1, 5))
    out = []
    for _ in range(n):
        x1, y1 = draw(finite), draw(finite)
        w, h = draw(st.floats(1e-3, 1e5)), draw(st.floats(1e-3, 1e5))
        out.append([x1, y1, x1 + w, y1 + h])
    return [b for b in out if b[2] > b[0] and b[3] > b[1]] or [[0.0, 0.0, 1.0, 1.0]]


@settings(max_examples=200, deadline=None)
@given(valid_boxes(), st.sampled_from(["list", "qwen", "internvl", "r1"]))
def test_every_form_round_trips_exactly(boxes, form):
    p = parse_answer(write_boxes(boxes, form))
    assert p.ok, p.reason
    assert p.boxes.tolist() == boxes


@settings(max_examples=100, deadline=None)
@given(st.lists(st.lists(finite, min_size=4, max_size=4), min_size=1, max_size=6))
def test_iou_matrix_properties(rows):
    a = np.array(rows)
    m = iou_matrix(a, a)
    assert np.isfinite(m).all() and m.min() >= 0 and m.max() <= 1
    np.testing.assert_allclose(m, m.T, atol=1e-12)
    w, h = a[:, 2] - a[:, 0], a[:, 3] - a[:, 1]
    positive = (w > 0) & (h > 0) & (w * h > 0)  # w * h can underflow to 0
    np.testing.assert_allclose(np.diag(m)[positive], 1.0)
    assert 0.0 <= match_iou(a, a[::-1]) <= 1.0


# ----------------------------------------------------------------------------------------------
# sanitize and IoU on arbitrary arrays

any_float = st.floats(allow_nan=True, allow_infinity=True)
REASONS = {"no_box", "bad_arity", "bad_image_size", "nan", "reversed", "absurd"}


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.lists(any_float, min_size=0, max_size=6), max_size=5) | st.just([[1, 2]]) | st.just("boxes"),
    any_float | st.integers(-5, 5000) | st.just("wide"),
    any_float | st.integers(-5, 5000),
)
def test_sanitize_never_raises_and_what_passes_lies_in_the_image(boxes, w, h):
    try:
        arr = np.array(boxes, dtype=object)  # ragged lists too
    except ValueError:
        arr = boxes
    clean, reason = sanitize(arr, w, h)
    assert reason is None or reason in REASONS
    assert clean.ndim == 2 and clean.shape[1] == 4
    if reason is None:
        assert len(clean) and np.isfinite(clean).all()
        assert (clean[:, 0::2] >= 0).all() and (clean[:, 0::2] <= float(w)).all()
        assert (clean[:, 1::2] >= 0).all() and (clean[:, 1::2] <= float(h)).all()
    else:
        assert len(clean) == 0


box_lists = st.lists(st.lists(any_float, min_size=4, max_size=4), max_size=6)


@settings(max_examples=300, deadline=None)
@given(box_lists, box_lists)
def test_match_iou_is_finite_and_in_range_on_any_numbers(a, b):
    pred, gt = np.array(a, dtype=np.float64).reshape(-1, 4), np.array(b, dtype=np.float64).reshape(-1, 4)
    v = match_iou(pred, gt)
    assert math.isfinite(v) and 0.0 <= v <= 1.0
    m = iou_matrix(pred, gt)
    assert m.shape == (len(pred), len(gt)) and np.isfinite(m).all() and ((m >= 0) & (m <= 1)).all()


# ----------------------------------------------------------------------------------------------
# the GRPO reward: the trainer's scoring of decoded answers, for every model family


class _Decoder:
    """``decode`` of a token row is the text we put there (one fake token per answer, then EOS)."""

    def __init__(self, texts, adapter):
        self.texts = texts
        self.adapter = adapter

    def decode(self, ids, finished):
        ids = ids[:-1] if finished and ids else ids
        return self.texts[ids[0]] if ids else ""


answer_text = (
    st.text(max_size=300)
    | nasty_text
    | st.builds(
        lambda b, f: write_boxes(b, f) if b else "[]",
        st.lists(st.lists(st.floats(-2000, 3000), min_size=4, max_size=4), max_size=3),
        st.sampled_from(["list", "qwen", "internvl", "r1"]),
    )
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(answer_text, min_size=1, max_size=4),
    st.sampled_from(["generic", "internvl", "qwen2_5_vl"]),
    st.integers(1, 4000),
    st.integers(1, 4000),
    st.floats(0, 3),
    st.floats(0, 3),
    st.lists(st.lists(st.floats(0, 500), min_size=4, max_size=4), min_size=0, max_size=3),
)
def test_grpo_rewards_are_finite_and_in_range_for_any_answer(texts, family, w, h, alpha, beta, gt):
    backend = _Decoder(texts, get_adapter(family))
    example = SimpleNamespace(width=w, height=h, boxes=gt, category=None, prompt_text="")
    cfg = SimpleNamespace(iou_weight=alpha, format_weight=beta)
    rows = [[i, 99] for i in range(len(texts))]
    out = score_group(backend, example, rows, [True] * len(texts), (w, h), cfg)
    assert len(out) == len(texts)
    for reward, iou, fmt in out:
        assert math.isfinite(reward) and -1e-12 <= reward <= alpha + beta + 1e-9
        assert 0.0 <= iou <= 1.0 and fmt in (0.0, 1.0)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from("abc"),
            st.floats(allow_nan=True, allow_infinity=True),
            st.booleans(),
            st.booleans(),
            st.none() | st.floats(allow_nan=True, allow_infinity=True),
        ),
        min_size=1,
        max_size=24,
    )
)
def test_difficulty_is_finite_and_in_range_for_any_rollouts(rows):
    df = pl.DataFrame(
        [dict(sample_id=s, iou=i, parsed_ok=ok, label_ok=lab, mean_logprob=lp) for s, i, ok, lab, lp in rows],
        schema={
            "sample_id": pl.String,
            "iou": pl.Float64,
            "parsed_ok": pl.Boolean,
            "label_ok": pl.Boolean,
            "mean_logprob": pl.Float64,
        },
    )
    out = s_diff_frame(df)
    assert out.height == len({r[0] for r in rows})
    for col in ("iou_mean", "iou_var", "iou_max", "format_rate", "p_sem", "s_diff"):
        v = out[col].to_numpy()
        assert np.isfinite(v).all() and (v >= 0).all() and (v <= 1).all(), (col, v)


# ----------------------------------------------------------------------------------------------
# untrusted readers: exchange answers, VOC XML, pickles


@settings(max_examples=300, deadline=None)
@given(
    st.text(max_size=400)
    | nasty_text
    | st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
        lambda c: (
            st.lists(c, max_size=5)
            | st.dictionaries(st.sampled_from(["bbox_2d", "bbox", "box", "x"]), c, max_size=3)
        ),
        max_leaves=12,
    )
)
def test_exchange_answer_and_prompt_parsers_never_raise(value):
    box, reason = parse_box(value)
    assert (box is None) != (reason is None)
    if box is not None:
        assert len(box) == 4
    if isinstance(value, str):
        assert isinstance(extract_expression(value), str)


xml_text = st.lists(
    st.sampled_from(
        [
            "<annotation>",
            "</annotation>",
            "<object>",
            "</object>",
            "<bndbox>",
            "</bndbox>",
            "<xmin>",
            "</xmin>",
            "<name>",
            "</name>",
            "<filename>",
            "</filename>",
            "<size>",
            "<width>",
            "</width>",
            "12",
            "-3",
            "nan",
            "1e309",
            "warning",
            "&amp;",
            "&x;",
            "<!DOCTYPE a>",
            "<?xml version='1.0'?>",
            "\x00",
            "é",
        ]
    ),
    max_size=40,
).map("".join)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(xml_text.map(str.encode) | st.binary(max_size=200))
def test_voc_reader_turns_any_bytes_into_one_image_or_one_reject(tmp_path, raw):
    path = tmp_path / "a.xml"
    path.write_bytes(raw)
    col = Collector("cctsdb", tmp_path)
    read_voc_file(col, path, "a.xml", "train", ImageIndex(tmp_path / "none"))
    images = len(col.images["source_id"]) + sum(r["kind"] == "image" for r in col.rejects)
    assert images == 1
    assert len({len(v) for v in col.objects.values()}) == 1  # every column grew together


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=120)
    | st.builds(
        lambda obj, p, cut: pickle.dumps(obj, protocol=p)[:cut],
        st.recursive(
            st.none() | st.integers() | st.text(max_size=8) | st.floats(),
            lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c, max_size=3),
            max_leaves=10,
        ),
        st.integers(0, 5),
        st.integers(0, 200),
    )
)
def test_safe_loads_only_ever_raises_its_two_errors(raw):
    try:
        safe_loads(raw)
    except (BadPickleError, UnsafePickleError) as e:
        assert "\n" not in str(e)
