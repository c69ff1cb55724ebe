"""Family adapters: prompts and, above all, the coordinate maps between a model's answers and the
original image (the bug class peer projects' users report most)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from transformers import Qwen2VLImageProcessor
from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

from core.models.adapters import (
    ADAPTERS,
    PROMPT_VERSION,
    TASKS,
    family_of,
    get_adapter,
    vision_token_ids,
)
from core.rewards import parse_answer, score_answer

FAMILIES = sorted(ADAPTERS)
EPS = 1e-9


def input_size_for(family: str, w: int, h: int) -> tuple[int, int]:
    """What the model sees: Qwen2.5-VL's smart_resize with its default budget; others: the original."""
    if family != "qwen2_5_vl":
        return w, h
    rh, rw = smart_resize(h, w, factor=28, min_pixels=56 * 56, max_pixels=28 * 28 * 1280)
    return rw, rh


def random_pixel_boxes(rng: np.random.Generator, w: int, h: int, n: int, min_wh: float = 0.0) -> np.ndarray:
    x1 = rng.uniform(0, w - min_wh, n)
    y1 = rng.uniform(0, h - min_wh, n)
    x2 = rng.uniform(np.minimum(x1 + min_wh, w), w)
    y2 = rng.uniform(np.minimum(y1 + min_wh, h), h)
    return np.stack([x1, y1, x2, y2], 1)


sizes = st.tuples(st.integers(32, 4000), st.integers(32, 4000)).filter(lambda s: max(s) / min(s) < 20)


# ---------------------------------------------------------------------------- hand-computed anchors
def test_internvl_boxes_are_per_mille_of_the_original_image():
    ad = get_adapter("internvl")
    text = ad.answer_text([[192, 108, 960, 540]], "car", (1920, 1080), (448, 448))
    assert text == "<ref>car</ref><box>[[100, 100, 500, 500]]</box>"
    # the input size (tiles) plays no part: 0-1000 refers to the whole original image
    assert ad.to_pixels([[100, 100, 500, 500]], (1920, 1080), (1, 1)).tolist() == [[192, 108, 960, 540]]


def test_qwen_boxes_are_pixels_of_the_resized_input():
    ad = get_adapter("qwen2_5_vl")
    # 1280x720 -> smart_resize -> 1288x728 (multiples of 28)
    assert input_size_for("qwen2_5_vl", 1280, 720) == (1288, 728)
    text = ad.answer_text([[640, 360, 1280, 720]], "car", (1280, 720), (1288, 728))
    assert text == '[{"bbox_2d": [644, 364, 1288, 728], "label": "car"}]'
    back = ad.to_pixels([[644, 364, 1288, 728]], (1280, 720), (1288, 728))
    np.testing.assert_allclose(back, [[640, 360, 1280, 720]])


def test_qwen_answer_read_as_original_pixels_would_be_wrong():
    """The peer-project bug: treating resized-input pixels as original pixels costs IoU."""
    ad = get_adapter("qwen2_5_vl")
    orig, ins = (1920, 1080), input_size_for("qwen2_5_vl", 1920, 1080)
    assert ins != orig
    gt = np.array([[1000.0, 500.0, 1900.0, 1000.0]])
    text = ad.answer_text(gt, "car", orig, ins)
    right = score_answer(text, gt, *orig, to_pixels=ad.pixel_mapper(orig, ins))
    wrong = score_answer(text, gt, *orig, to_pixels=None)
    assert right.iou > 0.99
    assert wrong.iou < 0.5


def test_generic_is_original_pixels_json():
    ad = get_adapter("generic")
    assert ad.answer_text([[1.4, 2.5, 30.2, 40.7]], "bus", (100, 50), (100, 50)) == (
        '[{"bbox_2d": [1, 3, 30, 41], "label": "bus"}]'
    )


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=60, deadline=None)
@given(size=sizes, seed=st.integers(0, 2**32 - 1))
def test_from_pixels_inverts_to_pixels_exactly_on_the_grid(family, size, seed):
    ad = get_adapter(family)
    w, h = size
    ins = input_size_for(family, w, h)
    mx, my = ad.grid_max((w, h), ins)
    rng = np.random.default_rng(seed)
    xs = np.sort(rng.integers(0, int(mx) + 1, (50, 2)), 1)
    ys = np.sort(rng.integers(0, int(my) + 1, (50, 2)), 1)
    keep = (xs[:, 1] > xs[:, 0]) & (ys[:, 1] > ys[:, 0])
    m = np.stack([xs[:, 0], ys[:, 0], xs[:, 1], ys[:, 1]], 1)[keep].astype(float)
    back = ad.from_pixels(ad.to_pixels(m, (w, h), ins), (w, h), ins)
    np.testing.assert_array_equal(back, m)


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=60, deadline=None)
@given(size=sizes, seed=st.integers(0, 2**32 - 1))
def test_to_pixels_of_from_pixels_is_within_half_a_grid_step(family, size, seed):
    ad = get_adapter(family)
    w, h = size
    ins = input_size_for(family, w, h)
    sx, sy = ad.grid_step((w, h), ins)
    rng = np.random.default_rng(seed)
    p = random_pixel_boxes(rng, w, h, 50, min_wh=2 * max(sx, sy))
    m = ad.from_pixels(p, (w, h), ins)
    assert np.array_equal(m, np.round(m)), "the model writes integers"
    err = np.abs(ad.to_pixels(m, (w, h), ins) - p)
    bound = np.array([sx, sy, sx, sy]) / 2 + 1e-6
    assert (err <= bound).all(), (err.max(0), bound)


@pytest.mark.parametrize("family", FAMILIES)
def test_thin_boxes_stay_valid_targets(family):
    ad = get_adapter(family)
    orig = (3000, 2000)
    ins = input_size_for(family, *orig)
    sx, sy = ad.grid_step(orig, ins)
    # narrower than one model unit, including at the far edges of the image
    p = np.array([[10.0, 10.0, 10.2, 10.1], [2999.8, 1999.9, 3000.0, 2000.0], [0.0, 0.0, 0.1, 0.1]])
    m = ad.from_pixels(p, orig, ins)
    assert (m[:, 2] > m[:, 0]).all() and (m[:, 3] > m[:, 1]).all()
    mx, my = ad.grid_max(orig, ins)
    assert (m >= 0).all() and (m[:, [0, 2]] <= mx).all() and (m[:, [1, 3]] <= my).all()
    err = np.abs(ad.to_pixels(m, orig, ins) - p)
    assert (err < 1.5 * np.array([sx, sy, sx, sy])).all()
    assert parse_answer(ad.answer_text(p, "x", orig, ins)).ok


@pytest.mark.parametrize("family", FAMILIES)
@settings(max_examples=40, deadline=None)
@given(size=sizes, n=st.integers(1, 5), seed=st.integers(0, 2**32 - 1), task=st.sampled_from(TASKS))
def test_answer_text_parses_back_to_the_boxes(family, size, n, seed, task):
    """SFT target -> the shared parser -> to_pixels recovers the boxes within one grid unit."""
    ad = get_adapter(family)
    w, h = size
    ins = input_size_for(family, w, h)
    sx, sy = ad.grid_step((w, h), ins)
    p = random_pixel_boxes(np.random.default_rng(seed), w, h, n, min_wh=2 * max(sx, sy))
    label = ad.default_label(task, "the small red car", "traffic_light")
    text = ad.answer_text(p, label, (w, h), ins)
    parsed = parse_answer(text)
    assert parsed.ok, (text, parsed.reason)
    assert parsed.labels == [label] * n
    back = ad.to_pixels(parsed.boxes, (w, h), ins)
    assert (np.abs(back - p) <= np.array([sx, sy, sx, sy]) + EPS).all()
    scored = score_answer(text, p, w, h, to_pixels=ad.pixel_mapper((w, h), ins))
    assert scored.ok and scored.iou > 0.5


# ---------------------------------------------------------------------------- input size from the processor
@pytest.mark.parametrize("size", [(1280, 720), (720, 1280), (333, 517), (1920, 1080), (64, 900)])
def test_qwen_input_size_comes_from_the_processor_grid(size):
    proc = Qwen2VLImageProcessor(min_pixels=4 * 28 * 28, max_pixels=200 * 28 * 28)

    class P:  # the adapter reads only the image processor's patch size
        image_processor = proc

    images = [Image.new("RGB", size), Image.new("RGB", (size[1], size[0]))]
    out = proc(images=images, return_tensors="pt")
    got = get_adapter("qwen2_5_vl").input_sizes(out, P, [im.size for im in images])
    for im, (gw, gh) in zip(images, got, strict=True):
        rh, rw = smart_resize(
            im.size[1], im.size[0], factor=28, min_pixels=4 * 28 * 28, max_pixels=200 * 28 * 28
        )
        assert (gw, gh) == (rw, rh)
        assert gw % 28 == 0 and gh % 28 == 0
    with pytest.raises(ValueError, match="image grids"):
        get_adapter("qwen2_5_vl").input_sizes(out, P, [size])
    # InternVL's grid is the original image whatever the processor did
    assert get_adapter("internvl").input_sizes({"pixel_values": torch.zeros(1)}, None, [size]) == [size]


# ---------------------------------------------------------------------------- prompts and registry
@pytest.mark.parametrize("family", FAMILIES)
def test_prompts_per_task(family):
    ad = get_adapter(family)
    rec = ad.build_messages("rec", "the white van behind the bus", "car")
    ground = ad.build_messages("ground", "traffic cone", "traffic_cone")
    for msgs, needle in ((rec, "the white van behind the bus"), (ground, "traffic cone")):
        assert len(msgs) == 1 and msgs[0]["role"] == "user"
        content = msgs[0]["content"]
        assert content[0] == {"type": "image"}
        assert needle in content[1]["text"]
    assert rec[0]["content"][1]["text"] != ground[0]["content"][1]["text"].replace("traffic cone", "x")
    with pytest.raises(ValueError, match="unknown task"):
        ad.build_messages("caption", "x", None)


def test_prompt_version_and_registry():
    assert isinstance(PROMPT_VERSION, str) and PROMPT_VERSION
    assert set(ADAPTERS) == {"internvl", "qwen2_5_vl", "generic"}
    assert family_of("internvl") == "internvl"
    assert family_of("qwen2_5_vl") == "qwen2_5_vl"
    assert family_of("llava") == "generic" and family_of(None) == "generic"
    with pytest.raises(ValueError, match="unknown model family"):
        get_adapter("gpt")


def test_vision_token_ids_cover_tokenizer_and_config():
    class Tok:
        def get_vocab(self):
            return {"<img>": 3, "</img>": 4, "<IMG_CONTEXT>": 5, "hello": 9, "<|image_pad|>": 7}

    class Cfg:
        image_token_id = 5
        video_token_id = 11

    assert vision_token_ids(Tok(), Cfg()) == [3, 4, 5, 7, 11]
