"""Model-family adapters: prompts, answer conventions and coordinate maps, one place per family.

The project keeps one box convention everywhere: ``[x1, y1, x2, y2]`` float pixels of the original
image (see data_schemas). A model family speaks its own convention; the adapter is the only code
that converts, in both directions (targets for SFT, predictions for scoring), so the two
directions cannot drift apart.

| family         | answer text                                          | numbers in the text          |
| -------------- | ---------------------------------------------------- | ---------------------------- |
| ``internvl``   | ``<ref>car</ref><box>[[x1, y1, x2, y2], ...]</box>`` | integers 0-1000 of the image |
| ``qwen2_5_vl`` | ``[{"bbox_2d": [x1, y1, x2, y2], "label": "car"}]``  | integer pixels of the resized |
|                |                                                      | input (smart_resize, x28)    |
| ``generic``    | the same JSON as qwen2_5_vl                          | integer pixels of the original |

Sizes are always ``(width, height)``. ``input_size`` is the size of the image the model actually
saw; only qwen2_5_vl needs it, and it must come from the processor's output (``image_grid_thw``
times the patch size, see ``input_sizes``), never from a guess of the resize rule.

Rounding guarantees (checked by tests/test_adapters.py for random boxes and image sizes):
- ``from_pixels(to_pixels(m)) == m`` exactly for every integer box ``m`` on the model grid;
- ``|to_pixels(from_pixels(p)) - p| <= step / 2`` per coordinate (plus float error), where
  ``step = grid_step(orig_size, input_size)`` is one model unit in original pixels
  (internvl: ``W / 1000``; qwen2_5_vl: ``W / W_in``; generic: 1), for boxes inside the image and at
  least one unit wide; a thinner box is widened to one unit (error < 1.5 steps) so that every
  target stays a valid, non-degenerate answer.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

# Bump when any template or answer convention below changes: scores record it (score_runs).
PROMPT_VERSION = "grounding-v1"

TASKS = ("rec", "ground")

Size = tuple[int, int]  # (width, height)


def as_boxes(boxes: Any) -> np.ndarray:
    """Any box-like input (list of 4-lists, [4] or [N, 4] array, empty) as a float64 [N, 4] array."""
    arr = np.asarray(boxes if boxes is not None else [], dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 4), dtype=np.float64)
    return arr.reshape(-1, 4)


def _round_half_up(x: np.ndarray) -> np.ndarray:
    # np.rint rounds half to even; "half up" keeps the map monotone and easy to state.
    return np.floor(x + 0.5)


class Adapter:
    """Base adapter: the JSON-in-original-pixels convention (``generic``)."""

    family = "generic"
    # Tokens that mark vision input: a sampled one breaks the next forward ("Image features and
    # image tokens do not match"), so generation suppresses every one of them.
    vision_tokens: tuple[str, ...] = (
        "<img>",
        "</img>",
        "<IMG_CONTEXT>",
        "<video>",
        "<|vision_start|>",
        "<|vision_end|>",
        "<|vision_pad|>",
        "<|image_pad|>",
        "<|video_pad|>",
    )

    PROMPTS = {
        "rec": (
            'Find the one object that this expression describes: "{text}". Answer with JSON '
            '[{{"bbox_2d": [x1, y1, x2, y2], "label": "..."}}] in pixels of the image.'
        ),
        "ground": (
            'Find every {text} in the image. Answer with JSON [{{"bbox_2d": [x1, y1, x2, y2], "label": "{text}"}}, ...] '
            "in pixels of the image, one entry per object."
        ),
    }

    # ---- prompts --------------------------------------------------------------------------------
    def prompt(self, task: str, prompt_text: str, category: str | None = None) -> str:
        if task not in self.PROMPTS:
            raise ValueError(f"unknown task {task!r} (expected one of {', '.join(TASKS)})")
        return self.PROMPTS[task].format(text=prompt_text.strip())

    def build_messages(self, task: str, prompt_text: str, category: str | None = None) -> list[dict]:
        """One user turn: the image first, then the task's instruction (chat-template content list)."""
        return [
            {
                "role": "user",
                "content": [
                    {"type": "image"},
                    {"type": "text", "text": self.prompt(task, prompt_text, category)},
                ],
            }
        ]

    def default_label(self, task: str, prompt_text: str, category: str | None) -> str:
        """Label written in an SFT target: the category's name when known, else the prompt text."""
        return category.replace("_", " ") if category else prompt_text.strip()

    # ---- coordinates ----------------------------------------------------------------------------
    def extent(self, orig_size: Size, input_size: Size) -> tuple[float, float]:
        """The model's coordinate range along x and y: it writes integers in [0, extent]."""
        return float(orig_size[0]), float(orig_size[1])

    def grid_max(self, orig_size: Size, input_size: Size) -> tuple[float, float]:
        """Largest coordinate the model can write along x and y (targets are clipped to it)."""
        return self.extent(orig_size, input_size)

    def grid_step(self, orig_size: Size, input_size: Size) -> tuple[float, float]:
        """One model unit in original pixels: the resolution of the model's answers."""
        ex, ey = self.extent(orig_size, input_size)
        return orig_size[0] / ex, orig_size[1] / ey

    def to_pixels(self, boxes_model: Any, orig_size: Size, input_size: Size) -> np.ndarray:
        """Boxes as written by the model -> float pixels of the original image (no clipping: the
        reward's sanitiser decides what an out-of-image box means)."""
        b = as_boxes(boxes_model)
        ex, ey = self.extent(orig_size, input_size)
        # multiply before dividing: 500 * 1920 / 1000 is exactly 960, 500 / (1000 / 1920) is not
        return b * np.array(tuple(orig_size) * 2, dtype=np.float64) / np.array([ex, ey, ex, ey])

    def from_pixels(self, boxes_pixels: Any, orig_size: Size, input_size: Size) -> np.ndarray:
        """Original-pixel boxes -> the integers the model should write (clipped to its grid)."""
        b = as_boxes(boxes_pixels)
        ex, ey = self.extent(orig_size, input_size)
        mx, my = self.grid_max(orig_size, input_size)
        scaled = b * np.array([ex, ey, ex, ey]) / np.array(tuple(orig_size) * 2, dtype=np.float64)
        m = np.clip(_round_half_up(scaled), 0.0, np.array([mx, my, mx, my]))
        # A box thinner than one model unit would round to zero width, which the parser rejects
        # ("reversed"): widen it to one unit, inside the grid, so every target is a valid answer.
        for lo, hi, top in ((0, 2, mx), (1, 3, my)):
            thin = m[:, hi] <= m[:, lo]
            m[thin, hi] = np.minimum(m[thin, lo] + 1.0, top)
            m[thin, lo] = m[thin, hi] - 1.0
        return m

    def pixel_mapper(self, orig_size: Size, input_size: Size):
        """``to_pixels`` bound to one image: the ``to_pixels=`` callable of ``rewards.score_answer``."""
        return lambda boxes: self.to_pixels(boxes, orig_size, input_size)

    # ---- answers --------------------------------------------------------------------------------
    def format_boxes(self, boxes_model: np.ndarray, label: str) -> str:
        items = [{"bbox_2d": [int(v) for v in b], "label": label} for b in boxes_model]
        return json.dumps(items, ensure_ascii=False)

    def answer_text(self, boxes_xyxy_orig: Any, label: str, orig_size: Size, input_size: Size) -> str:
        """The SFT target for these ground-truth boxes, in the family's own convention."""
        return self.format_boxes(self.from_pixels(boxes_xyxy_orig, orig_size, input_size), label)

    # ---- processor outputs ----------------------------------------------------------------------
    def input_sizes(self, inputs: Any, processor: Any, orig_sizes: Sequence[Size]) -> list[Size]:
        """The size of the image the model saw, per request of a processor batch."""
        return [tuple(s) for s in orig_sizes]


class InternVLAdapter(Adapter):
    """InternVL 2.5/3 (``*-hf`` checkpoints): boxes normalised to 0-1000 of the whole image.

    The 0-1000 grid refers to the original image, whatever tiling the processor chose, so the input
    size plays no part in the map.
    """

    family = "internvl"
    NORM = 1000.0
    # InternVL's own grounding phrasing: the referred text goes inside <ref></ref>.
    PROMPTS = {
        "rec": "Please provide the bounding box coordinate of the one object this expression describes: <ref>{text}</ref>",
        "ground": "Please provide the bounding box coordinates of every <ref>{text}</ref> in the image.",
    }

    def default_label(self, task: str, prompt_text: str, category: str | None) -> str:
        # InternVL repeats the referring text in <ref> (the expression for rec, the category for ground).
        return prompt_text.strip()

    def extent(self, orig_size: Size, input_size: Size) -> tuple[float, float]:
        return self.NORM, self.NORM

    def format_boxes(self, boxes_model: np.ndarray, label: str) -> str:
        inner = ", ".join("[" + ", ".join(str(int(v)) for v in b) + "]" for b in boxes_model)
        return f"<ref>{label}</ref><box>[{inner}]</box>"


class Qwen25VLAdapter(Adapter):
    """Qwen2.5-VL: absolute integer pixels of the *resized* input image (``smart_resize``)."""

    family = "qwen2_5_vl"
    PROMPTS = {
        "rec": 'Locate the one object that "{text}" describes, and output its bbox coordinates in JSON format.',
        "ground": "Locate every {text} in the image, and output all their bbox coordinates in JSON format.",
    }

    def extent(self, orig_size: Size, input_size: Size) -> tuple[float, float]:
        return float(input_size[0]), float(input_size[1])

    def input_sizes(self, inputs: Any, processor: Any, orig_sizes: Sequence[Size]) -> list[Size]:
        # image_grid_thw is (t, h, w) in patches of the resized image; one row per image, in order.
        grid = inputs["image_grid_thw"]
        grid = grid.tolist() if hasattr(grid, "tolist") else list(grid)
        patch = int(processor.image_processor.patch_size)
        if len(grid) != len(orig_sizes):
            raise ValueError(f"processor returned {len(grid)} image grids for {len(orig_sizes)} images")
        return [(int(w) * patch, int(h) * patch) for _, h, w in grid]


ADAPTERS: dict[str, Adapter] = {a.family: a for a in (Adapter(), InternVLAdapter(), Qwen25VLAdapter())}

# config.model_type -> family; anything else falls back to ``generic``.
MODEL_TYPES = {"internvl": "internvl", "internvl_chat": "internvl", "qwen2_5_vl": "qwen2_5_vl"}


def get_adapter(family: str) -> Adapter:
    try:
        return ADAPTERS[family]
    except KeyError:
        raise ValueError(f"unknown model family {family!r} (known: {', '.join(ADAPTERS)})") from None


def family_of(model_type: str | None) -> str:
    return MODEL_TYPES.get(model_type or "", "generic")


def vision_token_ids(tokenizer: Any, config: Any = None) -> list[int]:
    """Every vision placeholder id the tokenizer knows (and the config names), to suppress them."""
    ids: set[int] = set()
    vocab = tokenizer.get_vocab()
    for tok in Adapter.vision_tokens:
        if tok in vocab:
            ids.add(int(vocab[tok]))
    for name in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"):
        v = getattr(config, name, None) if config is not None else None
        if isinstance(v, int) and v >= 0:
            ids.add(v)
    return sorted(ids)
