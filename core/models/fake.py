"""``FakeBackend``: a deterministic noisy oracle behind the ``Backend`` protocol, for fast tests.

Its answers are text in the family's own convention, so the adapter, parser and reward paths they
take are the real ones.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.models.adapters import PROMPT_VERSION, Adapter, as_boxes, get_adapter
from core.models.protocol import Completion, GenConfig, Request
from core.rewards import score_answer


def _uniform(*parts: Any) -> float:
    h = hashlib.sha256("\x1e".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") / 2.0**64


def _fake_input_size(family: str, size: tuple[int, int]) -> tuple[int, int]:
    if family != "qwen2_5_vl":
        return size
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize  # heavy: only here

    h, w = smart_resize(size[1], size[0], factor=28, min_pixels=56 * 56, max_pixels=28 * 28 * 1280)
    return w, h


MALFORMED = (
    "I cannot find it in the image.",
    "[12, 40, 88",  # cut off
    "[[10, 20, 30]]",  # three numbers
    "<ref>thing</ref><box>[[5, 6, x, 8]]</box>",
    '[{"bbox_2d": [50, 60, 20, 10], "label": "car"}]',  # reversed
    "The answer is somewhere on the left.",
)


@dataclass
class FakeBackend:
    """Deterministic noisy oracle: answers built from the request's ground truth.

    Each sample gets a difficulty ``u`` in [0, 1) from a hash of its text; its answers are *good*
    (boxes jittered by 2% of their size), *noisy* (jittered by ``noise``, sometimes a box dropped or
    the wrong label) or *malformed* (text the parser rejects), drawn per answer from
    ``mix = (good, noisy, malformed)`` tilted by ``u`` with weight ``spread`` (0: every sample uses
    ``mix`` exactly). Everything derives from sha256 of (seed, sample text, k), k the answer's
    index: reruns are identical, and temperature 0 returns n_samples copies of answer 0. Answers
    are written in ``family``'s convention, so the adapter and parser paths are the real ones.
    """

    family: str = "generic"
    mix: tuple[float, float, float] = (0.6, 0.25, 0.15)
    noise: float = 0.25
    spread: float = 0.6
    seed: int = 0
    name: str = "fake"
    prompt_version: str = PROMPT_VERSION
    adapter: Adapter = field(init=False, repr=False)
    fingerprint: str = field(init=False)

    def __post_init__(self):
        if len(self.mix) != 3 or min(self.mix) < 0 or sum(self.mix) <= 0:
            raise ValueError(f"mix must be three non-negative weights, got {self.mix}")
        total = float(sum(self.mix))
        self.mix = tuple(float(m) / total for m in self.mix)
        self.adapter = get_adapter(self.family)
        params = {k: getattr(self, k) for k in ("family", "mix", "noise", "spread", "seed", "prompt_version")}
        self.fingerprint = hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()

    def _kind(self, r: Request, k: int, gen_seed: int) -> str:
        u = _uniform("difficulty", self.seed, r.seed_text())
        good = self.mix[0] * (1 - self.spread) + self.spread * (1 - u)
        rest = 1 - good
        bad_share = self.mix[2] / (self.mix[1] + self.mix[2]) if self.mix[1] + self.mix[2] > 0 else 0.0
        x = _uniform("kind", self.seed, gen_seed, r.seed_text(), k)
        if x < good:
            return "good"
        return "malformed" if x < good + rest * bad_share else "noisy"

    def _answer(self, r: Request, k: int, gen_seed: int) -> tuple[str, str]:
        kind = self._kind(r, k, gen_seed)
        rng = np.random.default_rng(int(_uniform("boxes", self.seed, gen_seed, r.seed_text(), k) * 2**63))
        w, h = r.size
        label = self.adapter.default_label(r.task, r.prompt_text, r.category)
        if kind == "malformed":
            return kind, MALFORMED[int(rng.integers(len(MALFORMED)))]
        gt = as_boxes(r.boxes)
        if gt.shape[0] == 0:  # no ground truth given: some box in the image
            x1, y1 = rng.uniform(0, 0.7) * w, rng.uniform(0, 0.7) * h
            gt = np.array([[x1, y1, x1 + 0.2 * w, y1 + 0.2 * h]])
        scale = 0.02 if kind == "good" else self.noise
        wh = np.maximum(gt[:, 2:] - gt[:, :2], 1.0)
        boxes = gt + rng.normal(0.0, scale, gt.shape) * np.concatenate([wh, wh], 1)
        if kind == "noisy" and gt.shape[0] > 1 and rng.random() < 0.3:
            boxes = boxes[:-1]
        if kind == "noisy" and rng.random() < 0.2:
            label = "something else"
        boxes = np.clip(boxes, 0, [w, h, w, h])
        insize = _fake_input_size(self.family, r.size)
        return kind, self.adapter.answer_text(boxes, label, r.size, insize)

    def sample(self, requests: Sequence[Request], n_samples: int, gen: GenConfig) -> list[list[Completion]]:
        out = []
        for r in requests:
            group = []
            for j in range(n_samples):
                kk = 0 if gen.temperature == 0 else j
                kind, text = self._answer(r, kk, gen.seed)
                lo, hi = {"good": (0.05, 0.4), "noisy": (0.4, 1.5), "malformed": (1.5, 3.5)}[kind]
                mean = -(lo + (hi - lo) * _uniform("lp", self.seed, gen.seed, r.seed_text(), kk))
                ids = tuple(text.encode("utf-8"))  # the fake's "tokens" are the answer's bytes
                insize = _fake_input_size(self.family, r.size)
                group.append(Completion.of(text, ids, [mean] * len(ids), insize))
            out.append(group)
        return out

    def logprobs(self, requests: Sequence[Request], answers: Sequence[Sequence[str]]) -> list[list[float]]:
        """Higher for answers closer to the ground truth: -0.1 at IoU 1, -2.6 at IoU 0, -3 unparseable."""
        if len(answers) != len(requests):
            raise ValueError(f"{len(answers)} answer lists for {len(requests)} requests")
        out = []
        for r, group in zip(requests, answers, strict=True):
            insize = _fake_input_size(self.family, r.size)
            fn = self.adapter.pixel_mapper(r.size, insize)
            vals = []
            for a in group:
                if r.boxes is None:
                    vals.append(-3.0 * _uniform("lp-answer", self.seed, r.seed_text(), a))
                    continue
                s = score_answer(a, as_boxes(r.boxes), r.width, r.height, to_pixels=fn)
                vals.append(-3.0 if not s.ok else -0.1 - 2.5 * (1.0 - s.iou))
            out.append(vals)
        return out
