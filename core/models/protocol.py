"""What a model backend is: requests in, raw completions out.

``Backend.sample(requests, n_samples, gen)`` returns n_samples (G) raw completions per request (text,
token ids, log-probs, the size of the image the model saw); parsing, the map to original pixels and
the reward are ``core.rewards.score_answer``'s, the one path scoring, evaluation and GRPO share.
``Backend.logprobs(requests, answers)`` scores given answers (mean token log-prob).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from core.errors import CurateError
from core.models.adapters import Adapter


class BackendError(CurateError):
    """A model that cannot be loaded or used; the message is one line for the user."""


@dataclass(frozen=True)
class Request:
    """One prompt: an image and what to find in it.

    ``width``/``height`` are the original image size the sample's boxes refer to. ``boxes`` (the
    ground truth, [N, 4] pixels) and ``key`` (e.g. the sample id) are read only by ``FakeBackend``,
    for the answer budget and for seeding; real backends never see the answer.
    """

    image: Any  # PIL.Image.Image (None is accepted by FakeBackend only)
    width: int
    height: int
    task: str
    prompt_text: str
    category: str | None = None
    boxes: Any = None
    key: str = ""

    @property
    def size(self) -> tuple[int, int]:
        return int(self.width), int(self.height)

    def seed_text(self) -> str:
        return "\x1f".join(
            [self.key, self.task, self.prompt_text, self.category or "", f"{self.width}x{self.height}"]
        )


@dataclass(frozen=True)
class GenConfig:
    """Sampling settings. ``temperature == 0`` means greedy decoding."""

    max_new_tokens: int = 48
    temperature: float = 1.0
    top_p: float = 1.0
    seed: int = 0

    def __post_init__(self):
        if self.max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1, got {self.max_new_tokens}")
        if not (self.temperature >= 0 and math.isfinite(self.temperature)):
            raise ValueError(f"temperature must be a finite number >= 0, got {self.temperature}")
        if not (0 < self.top_p <= 1):
            raise ValueError(f"top_p must be in (0, 1], got {self.top_p}")


@dataclass(frozen=True)
class Completion:
    """One sampled answer, raw: nothing parsed.

    ``token_ids`` (the EOS token included when the answer ended with one) and their raw-policy
    ``token_logprobs``; ``input_size``: (w, h) of the image the model saw, which the adapter's
    coordinate map needs; ``finished``: ended with EOS (not cut at the token budget).
    """

    text: str
    token_ids: tuple[int, ...]
    token_logprobs: tuple[float, ...]
    input_size: tuple[int, int]
    finished: bool = True

    @classmethod
    def of(
        cls,
        text: str,
        token_ids: Sequence[int],
        token_logprobs: Sequence[float],
        input_size: tuple[int, int],
        finished: bool = True,
    ) -> Completion:
        """A completion with plain-Python fields (ids and log-probs may come as tensors' lists)."""
        return cls(
            text=text,
            token_ids=tuple(int(t) for t in token_ids),
            token_logprobs=tuple(float(x) for x in token_logprobs),
            input_size=(int(input_size[0]), int(input_size[1])),
            finished=bool(finished),
        )

    @property
    def mean_logprob(self) -> float:
        """Mean log-prob of ``token_ids``; NaN without tokens."""
        lps = self.token_logprobs
        return float(sum(lps) / len(lps)) if lps else float("nan")


@runtime_checkable
class Backend(Protocol):
    name: str
    fingerprint: str
    family: str
    adapter: Adapter
    prompt_version: str

    def sample(
        self, requests: Sequence[Request], n_samples: int, gen: GenConfig
    ) -> list[list[Completion]]: ...

    def logprobs(
        self, requests: Sequence[Request], answers: Sequence[Sequence[str]]
    ) -> list[list[float]]: ...


def request_seed(seed: int, request: Request) -> int:
    """A 63-bit seed from the run seed and the request alone, so a request's samples do not depend
    on which batch it landed in (a resumed run redraws the same answers)."""
    h = hashlib.sha256(f"{seed}\x1e{request.seed_text()}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1
