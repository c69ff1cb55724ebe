"""Tiny real architectures built offline, shared-prefix sampling and the backends.

Every model here is built by core.models.tinymodel (no hub): InternVL and Qwen2.5-VL at ~1.5M
parameters, float32 on the CPU, so log-prob identities hold to 1e-4.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image
from transformers import AutoModelForImageTextToText, AutoProcessor

from core.models import backend as backend_mod
from core.models import fingerprint as fingerprint_mod
from core.models import hf as hf_mod
from core.models.adapters import get_adapter, vision_token_ids
from core.models.backend import load_backend
from core.models.fake import FakeBackend
from core.models.fingerprint import fingerprint_dir
from core.models.hf import TransformersBackend
from core.models.protocol import Backend, BackendError, GenConfig, Request
from core.models.sampling import _top_p_filter, completion_logprobs, sample
from core.models.tinymodel import build_tiny
from core.rewards import score_answer

FAMILIES = ["internvl", "qwen2_5_vl"]


@pytest.fixture(scope="module")
def tiny_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    return {f: build_tiny(f, root / f, seed=0) for f in FAMILIES}


@pytest.fixture(scope="module")
def loaded(tiny_dirs):
    out = {}
    for f, p in tiny_dirs.items():
        proc = AutoProcessor.from_pretrained(p)
        model = AutoModelForImageTextToText.from_pretrained(p, dtype=torch.float32).eval()
        out[f] = (model, proc)
    return out


def images():
    # non-square, different aspect ratios: Qwen2.5-VL gives them different token counts
    rng = np.random.default_rng(0)
    a = Image.fromarray(rng.integers(0, 255, (360, 640, 3), dtype=np.uint8))
    b = Image.fromarray(rng.integers(0, 255, (420, 300, 3), dtype=np.uint8))
    return [a, b]


PROMPTS = [("rec", "the small red car parked on the far left of the road", "car"), ("ground", "bus", "bus")]


def batch(family, proc, which=(0, 1)):
    ad = get_adapter(family)
    ims = images()
    texts = [
        proc.apply_chat_template(ad.build_messages(*PROMPTS[i]), add_generation_prompt=True, tokenize=False)
        for i in which
    ]
    return proc(images=[ims[i] for i in which], text=texts, padding=True, return_tensors="pt")


def sample_kwargs(model, proc, **kw):
    tok = proc.tokenizer
    base = dict(
        eos_token_ids=[tok.eos_token_id],
        suppress_token_ids=vision_token_ids(tok, model.config),
        pad_token_id=tok.pad_token_id,
    )
    return {**base, **kw}


# ---------------------------------------------------------------------------- the tiny builders
@pytest.mark.parametrize("family", FAMILIES)
def test_tiny_model_round_trips_through_auto_classes(family, tiny_dirs, loaded):
    model, proc = loaded[family]
    info = json.loads((tiny_dirs[family] / "tiny_build.json").read_text())
    n = sum(p.numel() for p in model.parameters())
    assert n == info["parameters"] and 1_000_000 <= n <= 5_000_000
    assert model.config.model_type == family
    tok = proc.tokenizer
    assert 512 <= len(tok) <= 1024
    # the named special tokens the processors read, and the chat template
    if family == "internvl":
        assert (tok.start_image_token, tok.end_image_token, tok.context_image_token) == (
            "<img>",
            "</img>",
            "<IMG_CONTEXT>",
        )
        # InternVL's answer tags are single tokens that decoding keeps
        ids = tok("<ref>car</ref><box>[[1, 2, 3, 4]]</box>", add_special_tokens=False)["input_ids"]
        assert tok.convert_ids_to_tokens(ids)[:4] == ["<ref>", "car", "</ref>", "<box>"]
        assert tok.decode(ids, skip_special_tokens=True) == "<ref>car</ref><box>[[1, 2, 3, 4]]</box>"
    else:
        assert (tok.image_token, tok.vision_start_token, tok.vision_end_token) == (
            "<|image_pad|>",
            "<|vision_start|>",
            "<|vision_end|>",
        )
    text = proc.apply_chat_template(
        get_adapter(family).build_messages("rec", "x", None), add_generation_prompt=True, tokenize=False
    )
    assert text.startswith("<|im_start|>user\n") and text.endswith("<|im_start|>assistant\n")
    # every vision special token is suppressed in generation
    sup = set(model.generation_config.suppress_tokens)
    assert set(vision_token_ids(tok, model.config)) <= sup
    assert model.config.image_token_id in sup
    assert tok.eos_token_id == model.generation_config.eos_token_id


@pytest.mark.parametrize("family", FAMILIES)
def test_image_token_counts(family, loaded):
    model, proc = loaded[family]
    inp = batch(family, proc)
    n_img = (inp["input_ids"] == model.config.image_token_id).sum(-1).tolist()
    if family == "internvl":
        assert n_img == [16, 16]  # one 112 px tile, patch 14, pixel shuffle 0.5
    else:
        # smart_resize of 640x360 and 300x420 under the tiny pixel budget, merged 2x2
        grid = inp["image_grid_thw"]
        assert n_img == (grid.prod(-1) // 4).tolist() and n_img[0] != n_img[1]


@pytest.mark.parametrize("family", FAMILIES)
def test_long_prompt_variant_has_at_least_256_image_tokens(family, tmp_path):
    p = build_tiny(family, tmp_path / "long", long_prompt=True)
    proc = AutoProcessor.from_pretrained(p)
    model = AutoModelForImageTextToText.from_pretrained(p).eval()
    inp = batch(family, proc, which=(0,))
    assert int((inp["input_ids"] == model.config.image_token_id).sum()) >= 256
    out = sample(model, inp, 2, max_new_tokens=4, **sample_kwargs(model, proc))
    assert out.tokens.shape == (2, 4)


def test_build_tiny_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="no tiny builder"):
        build_tiny("llava", tmp_path)
    with pytest.raises(ValueError, match="unknown dims"):
        build_tiny("internvl", tmp_path, hidden=3)
    with pytest.raises(ValueError, match="multiple of 28"):
        build_tiny("internvl", tmp_path, image_size=100)


# ---------------------------------------------------------------------------- sampling
def full_forward_logprobs(family, model, proc, which: int, completion: list[int]) -> list[float]:
    """Independent reference: one unpadded prompt + completion through the model's own forward
    (its own position ids, its own image handling), no cache."""
    inp = batch(family, proc, which=(which,))
    ids = torch.cat([inp["input_ids"], torch.tensor([completion])], -1)
    kw = {k: v for k, v in inp.items() if k not in ("input_ids", "attention_mask", "mm_token_type_ids")}
    if "mm_token_type_ids" in inp:
        kw["mm_token_type_ids"] = torch.cat(
            [inp["mm_token_type_ids"], torch.zeros(1, len(completion), dtype=torch.long)], -1
        )
    if hasattr(model.model, "rope_deltas"):
        model.model.rope_deltas = None  # no stale state from an earlier generate
    with torch.no_grad():
        logits = model(input_ids=ids, attention_mask=torch.ones_like(ids), **kw).logits[0].float()
    lp = logits.log_softmax(-1)
    n = inp["input_ids"].shape[1]
    return [float(lp[n - 1 + j, t]) for j, t in enumerate(completion)]


@pytest.mark.parametrize("family", FAMILIES)
def test_sampled_logprobs_equal_a_fresh_full_forward(family, loaded):
    model, proc = loaded[family]
    inp = batch(family, proc)  # two prompts of different lengths: one is left-padded
    assert (inp["attention_mask"] == 0).any()
    k = 3
    gen = torch.Generator().manual_seed(1)
    roll = sample(
        model,
        inp,
        k,
        max_new_tokens=12,
        temperature=1.3,
        top_p=0.9,
        generator=gen,
        **sample_kwargs(model, proc),
    )
    assert roll.tokens.shape == (2 * k, 12)
    rows = roll.token_lists()
    means = roll.mean_logprobs()
    for i, toks in enumerate(rows):
        ref = full_forward_logprobs(family, model, proc, i // k, toks)
        got = roll.logprobs[i, : len(toks)].tolist()
        np.testing.assert_allclose(got, ref, atol=1e-4)
        assert abs(float(means[i]) - float(np.mean(ref))) < 1e-4
    # the teacher-forced scorer the trainer uses agrees too (features computed once, repeated k times)
    tf = completion_logprobs(model, inp, roll.tokens, roll.mask, k)
    torch.testing.assert_close(tf, roll.logprobs, atol=1e-4, rtol=0)
    # the G samples of a prompt differ (they are samples, not copies)
    assert len({tuple(r) for r in rows[:k]}) > 1


@pytest.mark.parametrize("family", FAMILIES)
def test_completion_logprobs_carry_gradients_to_vision_and_text(family, tiny_dirs):
    """The trainer's policy forward: one vision pass per prompt, gradients reach both towers."""
    model = AutoModelForImageTextToText.from_pretrained(tiny_dirs[family]).train()
    proc = AutoProcessor.from_pretrained(tiny_dirs[family])
    inp = batch(family, proc)
    comp = torch.randint(10, 200, (4, 5))
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[1, 3:] = False
    lp = completion_logprobs(model, inp, comp, mask, 2)
    assert lp.shape == (4, 5) and (lp[1, 3:] == 0).all() and (lp[mask] < 0).all()
    lp.sum().backward()
    vision = model.model.vision_tower if family == "internvl" else model.model.visual
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in vision.parameters())
    assert model.lm_head.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("family", FAMILIES)
def test_greedy_equals_generate_in_a_padded_batch(family, loaded):
    model, proc = loaded[family]
    inp = batch(family, proc)
    n = 16
    roll = sample(model, inp, 2, max_new_tokens=n, temperature=0, **sample_kwargs(model, proc))
    ref = model.generate(**inp, do_sample=False, max_new_tokens=n)[:, inp["input_ids"].shape[1] :]
    rows = roll.token_lists()
    for b in range(2):
        assert rows[2 * b] == rows[2 * b + 1]  # greedy: the G copies agree
        assert rows[2 * b] == ref[b, : len(rows[2 * b])].tolist()
        assert len(set(rows[2 * b])) > 3  # a sharp test: the tiny model does not repeat one token
    # each prompt alone (no padding) gives the same tokens as in the padded batch
    for b in range(2):
        alone = sample(
            model,
            batch(family, proc, which=(b,)),
            1,
            max_new_tokens=n,
            temperature=0,
            **sample_kwargs(model, proc),
        )
        assert alone.token_lists()[0] == rows[2 * b]


@pytest.mark.parametrize("family", FAMILIES)
def test_rows_stop_at_their_own_eos(family, loaded):
    model, proc = loaded[family]
    inp = batch(family, proc)
    kw = sample_kwargs(model, proc, eos_token_ids=[])
    free = sample(
        model, inp, 2, max_new_tokens=10, temperature=1.0, generator=torch.Generator().manual_seed(5), **kw
    )
    stop = free.tokens[0, 3].item()  # make row 0's 4th token an EOS
    kw["eos_token_ids"] = [stop]
    r = sample(
        model, inp, 2, max_new_tokens=10, temperature=1.0, generator=torch.Generator().manual_seed(5), **kw
    )
    first = [next((j for j, t in enumerate(row) if t == stop), None) for row in free.tokens.tolist()]
    for i, f in enumerate(first):
        n = 10 if f is None else f + 1
        assert int(r.lengths[i]) == n and bool(r.finished[i]) == (f is not None)
        assert r.tokens[i, :n].tolist() == free.tokens[i, :n].tolist()
        assert (r.tokens[i, n:] == kw["pad_token_id"]).all() and (r.logprobs[i, n:] == 0).all()
    assert r.token_lists(strip_eos=True)[0] == free.tokens[0, :3].tolist()


@pytest.mark.parametrize("family", FAMILIES)
def test_suppressed_tokens_never_appear_and_seeds_reproduce(family, loaded):
    model, proc = loaded[family]
    inp = batch(family, proc)
    greedy = sample(model, inp, 1, max_new_tokens=6, temperature=0, **sample_kwargs(model, proc))
    banned = sorted(set(greedy.tokens.flatten().tolist()))
    kw = sample_kwargs(model, proc, suppress_token_ids=banned)
    g = sample(model, inp, 1, max_new_tokens=6, temperature=0, **kw)
    assert not set(g.tokens.flatten().tolist()) & set(banned)

    def draw(seed):
        return sample(
            model, inp, 4, max_new_tokens=8, generator=torch.Generator().manual_seed(seed), **kw
        ).tokens

    assert torch.equal(draw(3), draw(3))
    assert not torch.equal(draw(3), draw(4))
    # per-prompt generators: a prompt's samples do not depend on its batch-mates
    gens = [torch.Generator().manual_seed(10), torch.Generator().manual_seed(11)]
    both = sample(model, inp, 3, max_new_tokens=8, generator=gens, **kw)
    alone = sample(
        model,
        batch(family, proc, which=(1,)),
        3,
        max_new_tokens=8,
        generator=[torch.Generator().manual_seed(11)],
        **kw,
    )
    assert both.token_lists()[3:] == alone.token_lists()


def test_top_p_keeps_the_smallest_set_reaching_p():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]]))
    keep = lambda p: torch.isfinite(_top_p_filter(logits, p))[0].tolist()  # noqa: E731
    assert keep(0.45) == [True, False, False, False]
    assert keep(0.7) == [True, True, False, False]
    assert keep(0.9) == [True, True, True, False]
    assert keep(1.0) == [True, True, True, True]
    assert keep(1e-6) == [True, False, False, False]  # always at least one
    # order does not matter
    perm = torch.isfinite(_top_p_filter(logits[:, [2, 0, 3, 1]], 0.7))[0].tolist()
    assert perm == [False, True, False, True]


def test_sample_argument_errors(loaded):
    model, proc = loaded["internvl"]
    inp = batch("internvl", proc)
    with pytest.raises(ValueError, match="group_size must be"):
        sample(model, inp, 0)
    with pytest.raises(ValueError, match="generators for 2 prompts"):
        sample(model, inp, 2, generator=[torch.Generator()])
    right = {k: v for k, v in inp.items()}
    right["attention_mask"] = inp["attention_mask"].flip(-1)
    with pytest.raises(ValueError, match="left-padded"):
        sample(model, right, 2)


# ---------------------------------------------------------------------------- TransformersBackend
def requests():
    ims = images()
    return [
        Request(ims[0], 640, 360, "rec", PROMPTS[0][1], "car", key="s0"),
        Request(ims[1], 300, 420, "ground", "bus", "bus", key="s1"),
    ]


@pytest.fixture(scope="module")
def backends(tiny_dirs):
    return {f: load_backend(str(p), device="cpu", batch_size=2) for f, p in tiny_dirs.items()}


@pytest.mark.parametrize("family", FAMILIES)
def test_backend_sample(family, backends, loaded):
    be = backends[family]
    assert isinstance(be, Backend) and be.family == family and len(be.fingerprint) == 64
    reqs = requests()
    gen = GenConfig(max_new_tokens=10, temperature=1.0, seed=7)
    out = be.sample(reqs, 3, gen)
    assert [len(g) for g in out] == [3, 3]
    for r, group in zip(reqs, out, strict=True):
        for c in group:
            assert 1 <= len(c.token_ids) <= 10 and len(c.token_logprobs) == len(c.token_ids)
            assert c.mean_logprob == pytest.approx(np.mean(c.token_logprobs))
            assert c.text == be.decode(list(c.token_ids), c.finished)  # raw: the decoded ids
            if family == "qwen2_5_vl":
                assert c.input_size != r.size and c.input_size[0] % 28 == 0 and c.input_size[1] % 28 == 0
            else:
                assert c.input_size == r.size
    if family == "qwen2_5_vl":  # the input size is the processor's, read from image_grid_thw
        _, proc = loaded[family]
        grid = batch(family, proc)["image_grid_thw"]
        assert [c[0].input_size for c in out] == [(int(w) * 14, int(h) * 14) for _, h, w in grid.tolist()]
    greedy = be.sample(reqs, 2, GenConfig(max_new_tokens=6, temperature=0))
    assert all(g[0].token_ids == g[1].token_ids for g in greedy)
    # deterministic, and independent of the batch a request lands in
    again = be.sample(reqs[::-1], 3, gen)
    assert [c.token_ids for c in again[1]] == [c.token_ids for c in out[0]]
    assert [c.text for c in again[0]] == [c.text for c in out[1]]


@pytest.mark.parametrize("family", FAMILIES)
def test_backend_logprobs_match_a_full_forward(family, backends, loaded):
    be = backends[family]
    model, proc = loaded[family]
    reqs = requests()
    ad = get_adapter(family)
    answers = [
        [ad.answer_text([[10, 20, 200, 100]], "car", reqs[0].size, (280, 168)), "no idea"],
        [ad.answer_text([[5, 5, 50, 60], [100, 100, 290, 410]], "bus", reqs[1].size, (168, 280)), "[1, 2"],
    ]
    got = be.logprobs(reqs, answers)
    for i, group in enumerate(answers):
        for j, a in enumerate(group):
            toks = be.encode_answers([a])[0]
            assert toks[-1] == proc.tokenizer.eos_token_id
            ref = float(np.mean(full_forward_logprobs(family, model, proc, i, toks)))
            assert got[i][j] == pytest.approx(ref, abs=1e-4)
    # uneven answer counts per request are fine
    uneven = be.logprobs(reqs, [answers[0], answers[1][:1]])
    assert uneven[0] == pytest.approx(got[0], abs=1e-5) and uneven[1] == pytest.approx(got[1][:1], abs=1e-5)
    assert be.logprobs(reqs, [[], []]) == [[], []]


def test_fingerprint_is_stable_and_sensitive(tiny_dirs, tmp_path, monkeypatch):
    p = tiny_dirs["internvl"]
    assert fingerprint_dir(p) == fingerprint_dir(p)
    assert fingerprint_dir(build_tiny("internvl", tmp_path / "same", seed=0)) == fingerprint_dir(
        p
    )  # reproducible
    other = build_tiny("internvl", tmp_path / "other", seed=1)
    assert fingerprint_dir(other) != fingerprint_dir(p)
    monkeypatch.setattr(fingerprint_mod, "FULL_HASH_LIMIT", 0)  # sampled mode for huge checkpoints
    monkeypatch.setattr(fingerprint_mod, "_SAMPLE_BYTES", 1024)
    assert fingerprint_dir(p) == fingerprint_dir(p) != fingerprint_dir(other)


def test_load_backend_resolution(tmp_path, monkeypatch):
    assert isinstance(load_backend("fake"), FakeBackend)
    assert load_backend("fake:internvl").family == "internvl"
    with pytest.raises(BackendError, match="unknown model family"):
        load_backend("fake:gpt")
    monkeypatch.setattr(backend_mod, "EMBEDDED_TINY", tmp_path / "tiny")
    with pytest.raises(BackendError, match="python -m pipelines.base_model.tiny"):
        load_backend("tiny")
    monkeypatch.setattr(backend_mod, "EMBEDDED_BASE", tmp_path / "base")
    with pytest.raises(BackendError, match="make base-model"):
        load_backend("base")
    with pytest.raises(BackendError, match="not found"):
        load_backend(str(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(BackendError, match="no config.json"):
        load_backend(str(tmp_path / "empty"))


def test_embedded_tiny_path_is_inside_the_package():
    assert backend_mod.EMBEDDED_TINY.parent.name == "models"
    assert backend_mod.EMBEDDED_TINY.parent.parent.name == "core"


@pytest.mark.parametrize("flag", [False, True])
def test_remote_code_only_when_the_user_says_so(flag, monkeypatch):
    seen = []

    def fake_load(src, **kw):
        seen.append((kw.get("trust_remote_code"), kw.get("local_files_only")))
        raise OSError(f"{src} is not cached\nand more lines")

    monkeypatch.setattr("transformers.AutoProcessor.from_pretrained", fake_load)
    monkeypatch.setattr("transformers.AutoModelForImageTextToText.from_pretrained", fake_load)
    monkeypatch.setattr(hf_mod, "_hub_reachable", lambda: True)
    with pytest.raises(BackendError) as e:
        load_backend("someone/some-model", trust_remote_code=flag)
    assert "\n" not in str(e.value) and "someone/some-model" in str(e.value)
    assert seen == [(flag, True), (flag, False)]  # the local cache first, then the hub


def test_unreachable_hub_fails_fast_with_one_line(monkeypatch):
    monkeypatch.setattr(hf_mod, "_hub_reachable", lambda: False)
    with pytest.raises(BackendError, match="not in the Hugging Face cache, and the hub is unreachable") as e:
        load_backend("someone/not-cached-model")
    assert "\n" not in str(e.value)


def test_gen_config_validation():
    with pytest.raises(ValueError, match="max_new_tokens"):
        GenConfig(max_new_tokens=0)
    with pytest.raises(ValueError, match="temperature"):
        GenConfig(temperature=-1)
    with pytest.raises(ValueError, match="top_p"):
        GenConfig(top_p=0)
    assert GenConfig().max_new_tokens == 48 and GenConfig().temperature == 1.0


# ---------------------------------------------------------------------------- FakeBackend
GT = np.array([[100.0, 50.0, 400.0, 300.0]])


def fake_requests(n=20):
    return [
        Request(None, 640, 360, "rec", f"the car number {i}", "car", boxes=GT, key=f"k{i}") for i in range(n)
    ]


@pytest.mark.parametrize("family", ["generic", "internvl", "qwen2_5_vl"])
def test_fake_mix_controls_the_answers(family):
    reqs = fake_requests()
    gen = GenConfig(seed=0)

    def ious(be):
        out = be.sample(reqs, 8, gen)
        insize = out[0][0].input_size
        fn = be.adapter.pixel_mapper((640, 360), insize)
        return [[score_answer(c.text, GT, 640, 360, to_pixels=fn) for c in g] for g in out], out

    good, out = ious(FakeBackend(family=family, mix=(1, 0, 0), spread=0))
    assert all(s.ok and s.iou > 0.8 for g in good for s in g)
    bad, _ = ious(FakeBackend(family=family, mix=(0, 0, 1), spread=0))
    assert not any(s.ok for g in bad for s in g)
    mixed, out = ious(FakeBackend(family=family))
    flat = [s for g in mixed for s in g]
    assert 0.2 < np.mean([s.ok for s in flat]) < 0.98
    # the per-sample spread gives samples of different difficulty
    per_sample = [np.mean([s.iou for s in g]) for g in mixed]
    assert max(per_sample) - min(per_sample) > 0.3
    # logprobs: good answers more likely than malformed ones
    assert all(
        np.mean([c.mean_logprob for c, s in zip(g, sg, strict=True) if s.ok] or [0])
        > np.mean([c.mean_logprob for c, s in zip(g, sg, strict=True) if not s.ok] or [-9])
        for g, sg in zip(out, mixed, strict=True)
    )


def test_fake_is_deterministic():
    be = FakeBackend(family="internvl")
    reqs = fake_requests(5)
    a = be.sample(reqs, 4, GenConfig(seed=1))
    b = FakeBackend(family="internvl").sample(reqs, 4, GenConfig(seed=1))
    assert [[c.text for c in g] for g in a] == [[c.text for c in g] for g in b]
    c = be.sample(reqs, 4, GenConfig(seed=2))
    assert [[x.text for x in g] for g in a] != [[x.text for x in g] for g in c]
    greedy = be.sample(reqs, 4, GenConfig(temperature=0))
    assert all(len({x.text for x in g}) == 1 for g in greedy)
    assert FakeBackend().fingerprint == FakeBackend().fingerprint != FakeBackend(noise=0.5).fingerprint
    assert isinstance(be, Backend)


def test_fake_logprobs_rank_answers_by_quality():
    be = FakeBackend(family="qwen2_5_vl")
    r = fake_requests(1)[0]
    insize = be.sample([r], 1, GenConfig())[0][0].input_size
    ad = be.adapter
    exact = ad.answer_text(GT, "car", r.size, insize)
    off = ad.answer_text(GT + [[150, 100, 150, 50]], "car", r.size, insize)
    lp = be.logprobs([r], [[exact, off, "no box here"]])[0]
    assert lp[0] > lp[1] > lp[2] == -3.0
    with pytest.raises(ValueError):
        be.logprobs([r], [])


def test_transformers_backend_rejects_a_request_without_image(backends):
    be: TransformersBackend = backends["internvl"]
    with pytest.raises(BackendError, match="no image"):
        be.sample([Request(None, 10, 10, "rec", "x")], 1, GenConfig(max_new_tokens=2))
