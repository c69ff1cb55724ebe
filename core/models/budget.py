"""Answer token budgets: enough new tokens for the answer a sample's targets need.

A fixed ``max_new_tokens`` cuts multi-box answers: with the embedded tokenizer one InternVL box
takes about 22 tokens, so 48 tokens hold two boxes and a perfect 3-box answer scores IoU 0.66.
The budget of a request is instead measured on the model's own convention and tokenizer:

    n        = 1 for ``rec``, the number of target boxes for ``ground`` (at least 1)
    longest  = the family adapter's answer text for n boxes whose every coordinate is the widest
               number its grid allows (InternVL: 1000; pixel families: the image's width / height),
               labelled as the SFT targets are (``Adapter.default_label``)
    budget   = ceil(MARGIN * tokens(longest)) + SLACK

``tokens`` is the backend's tokenizer (a backend without one, like the fake, counts bytes, which
are its tokens). MARGIN and SLACK leave room for what the template does not write (other spacing,
a longer label, digits of a resized input); EOS is one of the SLACK tokens. A batch decodes to the
largest budget of its requests (``batch_budget``): a shorter answer ends at its EOS anyway. An
explicit ``--max-new-tokens`` replaces the budget (the old fixed limit).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

MARGIN = 1.25
SLACK = 8
RULE = f"ceil({MARGIN} * tokens(family answer for n targets at the widest coordinates)) + {SLACK}"


def n_answer_boxes(task: str, boxes) -> int:
    """Boxes a complete answer writes: one for ``rec``, every target for ``ground``."""
    if task == "rec":
        return 1
    n = len(np.asarray(boxes if boxes is not None else [], dtype=np.float64).reshape(-1, 4))
    return max(n, 1)


def longest_answer(adapter, task: str, prompt_text: str, category: str | None, n: int, size) -> str:
    """The family's answer text for ``n`` boxes at the widest coordinates of an image of ``size``."""
    ex, ey = adapter.extent(size, size)  # the input size is unknown before the processor: the original
    box = [round(ex), round(ey), round(ex), round(ey)]
    label = adapter.default_label(task, prompt_text, category)
    return adapter.format_boxes(np.array([box] * n, dtype=np.float64), label)


def count_tokens(backend, text: str) -> int:
    tokenizer = getattr(backend, "tokenizer", None)
    if tokenizer is None:
        return len(text.encode("utf-8"))
    return len(tokenizer(text, add_special_tokens=False)["input_ids"])


def answer_budget(backend, request) -> int:
    """New tokens an answer to ``request`` (a ``Request``) may take (module docstring)."""
    n = n_answer_boxes(request.task, request.boxes)
    text = longest_answer(
        backend.adapter, request.task, request.prompt_text, request.category, n, request.size
    )
    return math.ceil(MARGIN * count_tokens(backend, text)) + SLACK


def batch_budget(backend, requests: Sequence, override: int | None = None) -> int:
    """``override`` when given, else the largest budget of the batch's requests."""
    if override is not None:
        return int(override)
    return max(answer_budget(backend, r) for r in requests)
