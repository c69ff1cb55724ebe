"""The model behind scoring and training: a small protocol, a transformers backend and a fake.

``Backend.sample(requests, k, gen)`` returns k completions per request, each already parsed and
mapped to original-image pixels by the family adapter; ``Backend.logprobs(requests, answers)``
scores given answers (mean token log-prob). ``load_backend(spec)`` resolves what a user types:

| spec                  | backend                                                               |
| --------------------- | --------------------------------------------------------------------- |
| ``fake``, ``fake:internvl`` | ``FakeBackend``: deterministic noisy oracle for fast tests      |
| ``base``              | the embedded base model ``curate/models/base/`` (the default: sees    |
|                       | unseen scenes; ``make base-model`` rebuilds it)                       |
| ``tiny``              | the embedded tiny model folder ``curate/models/tiny/`` (fast tests)   |
| a folder              | ``TransformersBackend`` over a saved checkpoint                       |
| anything else         | a Hugging Face hub id (from the local cache: no network here)         |

Remote code is never run unless the user passes ``trust_remote_code=True`` themselves.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from curate.models.adapters import PROMPT_VERSION, Adapter, as_boxes, family_of, get_adapter, vision_token_ids
from curate.rewards import parse_answer, score_answer

EMBEDDED_TINY = Path(__file__).resolve().parent / "tiny"
EMBEDDED_BASE = Path(__file__).resolve().parent / "base"
EMBEDDED_HOW = {"tiny": "`python -m pipelines.build_tiny`", "base": "`make base-model`"}


def embedded_folder(spec: str) -> Path:
    """The folder of an embedded model (``base`` or ``tiny``); read at call time, so tests can move it."""
    return EMBEDDED_TINY if spec == "tiny" else EMBEDDED_BASE


# Files that define a checkpoint's behaviour; the fingerprint hashes the ones present.
_FINGERPRINT_FILES = (
    "config.json",
    "generation_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "chat_template.jinja",
    "chat_template.json",
    "processor_config.json",
    "preprocessor_config.json",
    "video_preprocessor_config.json",
)
_WEIGHT_SUFFIXES = (".safetensors", ".bin")
FULL_HASH_LIMIT = 4 << 30  # above this many bytes of weights, hash samples of each file
_SAMPLE_BYTES = 16 << 20


class BackendError(Exception):
    """A model that cannot be loaded or used; the message is one line for the user."""


# ----------------------------------------------------------------------------------------------
# protocol
@dataclass(frozen=True)
class Request:
    """One prompt: an image and what to find in it.

    ``width``/``height`` are the original image size the sample's boxes refer to. ``boxes`` (the
    ground truth, [N, 4] pixels) and ``key`` (e.g. the sample id) are read only by ``FakeBackend``
    and for seeding; real backends never see the answer.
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
    """One sampled answer.

    ``boxes``: [N, 4] float pixels of the original image, as the model wrote them mapped through its
    adapter (not clipped; empty when ``ok`` is False). ``mean_logprob``: mean raw-policy log-prob of
    ``token_ids`` (the EOS token included when the answer ended with one). ``input_size``: (w, h) of
    the image the model saw, needed to map its coordinates.
    """

    text: str
    token_ids: tuple[int, ...]
    mean_logprob: float
    boxes: np.ndarray
    input_size: tuple[int, int]
    ok: bool
    reason: str | None = None
    labels: tuple[str | None, ...] = ()
    token_logprobs: tuple[float, ...] = ()
    finished: bool = True


@runtime_checkable
class Backend(Protocol):
    name: str
    fingerprint: str
    family: str
    adapter: Adapter
    prompt_version: str

    def sample(self, requests: Sequence[Request], k: int, gen: GenConfig) -> list[list[Completion]]: ...

    def logprobs(
        self, requests: Sequence[Request], answers: Sequence[Sequence[str]]
    ) -> list[list[float]]: ...


def make_completion(
    adapter: Adapter,
    request: Request,
    text: str,
    token_ids: Sequence[int],
    token_logprobs: Sequence[float],
    input_size: tuple[int, int],
    finished: bool = True,
) -> Completion:
    """Parse ``text`` and map its boxes to original pixels: the one path both backends use."""
    parsed = parse_answer(text)
    boxes = adapter.to_pixels(parsed.boxes, request.size, input_size) if parsed.ok else as_boxes([])
    lps = tuple(float(x) for x in token_logprobs)
    mean = float(sum(lps) / len(lps)) if lps else float("nan")
    return Completion(
        text=text,
        token_ids=tuple(int(t) for t in token_ids),
        mean_logprob=mean,
        boxes=boxes,
        input_size=(int(input_size[0]), int(input_size[1])),
        ok=parsed.ok,
        reason=parsed.reason,
        labels=tuple(parsed.labels),
        token_logprobs=lps,
        finished=finished,
    )


def request_seed(seed: int, request: Request) -> int:
    """A 63-bit seed from the run seed and the request alone, so a request's samples do not depend
    on which batch it landed in (a resumed run redraws the same answers)."""
    h = hashlib.sha256(f"{seed}\x1e{request.seed_text()}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


# ----------------------------------------------------------------------------------------------
# fingerprints
def _hash_file(h, path: Path, sample: bool) -> None:
    size = path.stat().st_size
    h.update(f"{path.name}\x00{size}\x00".encode())
    with path.open("rb") as f:
        if not sample or size <= 4 * _SAMPLE_BYTES:
            while chunk := f.read(1 << 20):
                h.update(chunk)
            return
        # Header, two interior windows and the tail: any retrain or re-save changes these.
        for off in (0, size // 3, 2 * size // 3, size - _SAMPLE_BYTES):
            f.seek(off)
            h.update(f.read(_SAMPLE_BYTES))


def fingerprint_dir(path: str | Path) -> str:
    """sha256 over a checkpoint folder's config, tokenizer, processor and weight files.

    Weights are hashed in full up to ``FULL_HASH_LIMIT`` bytes in all; above that, each weight file
    contributes its size and four 16 MiB windows (a 15 GB model would otherwise take a minute).
    """
    root = Path(path)
    h = hashlib.sha256(b"curate-fingerprint-v1\x00")
    weights = sorted(p for p in root.iterdir() if p.is_file() and p.name.endswith(_WEIGHT_SUFFIXES))
    sample = sum(p.stat().st_size for p in weights) > FULL_HASH_LIMIT
    h.update(b"sampled" if sample else b"full")
    for name in _FINGERPRINT_FILES:
        if (root / name).is_file():
            _hash_file(h, root / name, sample=False)
    for p in weights:
        _hash_file(h, p, sample=sample)
    return h.hexdigest()


def fingerprint_model(model) -> str:
    """sha256 of a model's config and parameters in memory (when no folder is at hand)."""
    import torch

    h = hashlib.sha256(b"curate-fingerprint-model-v1\x00")
    h.update(model.config.to_json_string(use_diff=False).encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode() + struct.pack("<q", t.numel()) + str(t.dtype).encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# transformers
class TransformersBackend:
    """A ``transformers`` image-text-to-text model with its processor.

    Requests are processed in chunks of ``batch_size`` prompts; each chunk samples ``k`` answers per
    prompt with ``sampling.sample`` (one prefill per prompt, shared by its k answers).
    """

    prompt_version = PROMPT_VERSION

    def __init__(
        self,
        model,
        processor,
        *,
        name: str,
        fingerprint: str | None = None,
        family: str | None = None,
        batch_size: int = 8,
    ):
        self.model = model.eval()
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.tokenizer.padding_side = "left"
        self.name = name
        self.family = family or family_of(getattr(model.config, "model_type", None))
        self.adapter = get_adapter(self.family)
        self.fingerprint = fingerprint or fingerprint_model(model)
        self.batch_size = max(1, int(batch_size))
        self.suppress_ids = vision_token_ids(self.tokenizer, model.config)
        eos = model.generation_config.eos_token_id if model.generation_config is not None else None
        eos = eos if eos is not None else self.tokenizer.eos_token_id
        self.eos_ids = tuple(sorted({int(e) for e in (eos if isinstance(eos, list | tuple) else [eos])}))
        pad = self.tokenizer.pad_token_id
        self.pad_id = int(pad if pad is not None else self.eos_ids[0])

    @classmethod
    def from_pretrained(
        cls,
        path_or_hub_id: str | Path,
        *,
        trust_remote_code: bool = False,
        device: str = "auto",
        dtype: str = "auto",
        batch_size: int = 8,
        name: str | None = None,
    ) -> TransformersBackend:
        """Load a checkpoint folder or cached hub id. ``device="auto"``: CUDA when available, else
        CPU; ``dtype="auto"``: bfloat16 on CUDA, float32 on CPU."""
        import torch

        dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
        if dtype == "auto":
            torch_dtype = torch.bfloat16 if str(dev).startswith("cuda") else torch.float32
        else:
            torch_dtype = getattr(torch, dtype, None)
            if not isinstance(torch_dtype, torch.dtype):
                raise BackendError(f"unknown dtype {dtype!r} (use auto, float32, bfloat16, float16)")
        src = str(path_or_hub_id)
        processor, model = _load_pretrained(src, trust_remote_code, torch_dtype)
        model = model.to(dev)
        folder = Path(src) if Path(src).is_dir() else _cached_snapshot(src)
        fp = fingerprint_dir(folder) if folder is not None else fingerprint_model(model)
        return cls(model, processor, name=name or src, fingerprint=fp, batch_size=batch_size)

    @property
    def device(self):
        return self.model.device

    # ---- inputs ---------------------------------------------------------------------------------
    def prepare(self, requests: Sequence[Request]):
        """(processor batch on the model's device, input size per request)."""
        images, texts = [], []
        for r in requests:
            if r.image is None:
                raise BackendError(f"request {r.key or r.prompt_text!r} has no image")
            im = r.image.convert("RGB") if r.image.mode != "RGB" else r.image
            if im.size != r.size:
                # Boxes refer to (width, height); the model must see that geometry.
                im = im.resize(r.size)
            images.append(im)
            msgs = self.adapter.build_messages(r.task, r.prompt_text, r.category)
            texts.append(self.processor.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False))
        # Explicitly left: a checkpoint's tokenizer config may say "right", and decoding appends.
        inputs = self.processor(
            images=images, text=texts, padding=True, padding_side="left", return_tensors="pt"
        )
        sizes = self.adapter.input_sizes(inputs, self.processor, [r.size for r in requests])
        inputs = inputs.to(self.device)
        if "pixel_values" in inputs and inputs["pixel_values"].is_floating_point():
            inputs["pixel_values"] = inputs["pixel_values"].to(self.model.dtype)
        return inputs, sizes

    def _chunks(self, n: int):
        for i in range(0, n, self.batch_size):
            yield slice(i, min(n, i + self.batch_size))

    # ---- protocol -------------------------------------------------------------------------------
    def sample(self, requests: Sequence[Request], k: int, gen: GenConfig) -> list[list[Completion]]:
        import torch

        from curate.models.sampling import sample

        out: list[list[Completion]] = []
        for sl in self._chunks(len(requests)):
            chunk = list(requests[sl])
            inputs, sizes = self.prepare(chunk)
            gens = [torch.Generator(device=self.device).manual_seed(request_seed(gen.seed, r)) for r in chunk]
            roll = sample(
                self.model,
                inputs,
                k,
                max_new_tokens=gen.max_new_tokens,
                temperature=gen.temperature,
                top_p=gen.top_p,
                generator=gens,
                eos_token_ids=self.eos_ids,
                suppress_token_ids=self.suppress_ids,
                pad_token_id=self.pad_id,
            )
            ids = roll.token_lists()
            lps = [
                [lp for lp, m in zip(row, mrow, strict=True) if m]
                for row, mrow in zip(roll.logprobs.tolist(), roll.mask.tolist(), strict=True)
            ]
            fin = roll.finished.tolist()
            for b, r in enumerate(chunk):
                group = []
                for g in range(k):
                    i = b * k + g
                    text_ids = ids[i][:-1] if fin[i] and ids[i] else ids[i]
                    text = self.tokenizer.decode(text_ids, skip_special_tokens=False)
                    group.append(make_completion(self.adapter, r, text, ids[i], lps[i], sizes[b], fin[i]))
                out.append(group)
        return out

    def encode_answers(self, answers: Sequence[str]) -> list[list[int]]:
        """Token ids of complete answers: the text's tokens then EOS, as a sampled answer ends."""
        eos = self.eos_ids[0]
        return [self.tokenizer(a, add_special_tokens=False)["input_ids"] + [eos] for a in answers]

    def logprobs(self, requests: Sequence[Request], answers: Sequence[Sequence[str]]) -> list[list[float]]:
        import torch

        from curate.models.sampling import completion_logprobs

        if len(answers) != len(requests):
            raise ValueError(f"{len(answers)} answer lists for {len(requests)} requests")
        result: list[list[float]] = [[] for _ in requests]
        # Prompts with the same number of answers share a batch (completion_logprobs takes k per prompt).
        by_k: dict[int, list[int]] = {}
        for i, a in enumerate(answers):
            if len(a):
                by_k.setdefault(len(a), []).append(i)
        for k, idx in by_k.items():
            for sl in self._chunks(len(idx)):
                sel = idx[sl]
                inputs, _ = self.prepare([requests[i] for i in sel])
                toks = [t for i in sel for t in self.encode_answers(answers[i])]
                t_max = max(len(t) for t in toks)
                ids = torch.full((len(toks), t_max), self.pad_id, dtype=torch.long)
                mask = torch.zeros((len(toks), t_max), dtype=torch.bool)
                for j, t in enumerate(toks):
                    ids[j, : len(t)] = torch.tensor(t)
                    mask[j, : len(t)] = True
                with torch.no_grad():
                    lp = completion_logprobs(self.model, inputs, ids.to(self.device), mask.to(self.device), k)
                means = (lp.sum(-1) / mask.to(lp.device).sum(-1)).tolist()
                for n, i in enumerate(sel):
                    result[i] = [float(x) for x in means[n * k : (n + 1) * k]]
        return result


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _hub_reachable(timeout: float = 3.0) -> bool:
    """Whether the Hugging Face endpoint accepts a TCP connection (huggingface_hub would otherwise
    retry an unreachable host for minutes before failing)."""
    import socket
    from urllib.parse import urlparse

    from huggingface_hub import constants

    url = urlparse(constants.ENDPOINT)
    if constants.HF_HUB_OFFLINE or not url.hostname:
        return False
    try:
        socket.create_connection(
            (url.hostname, url.port or (443 if url.scheme == "https" else 80)), timeout
        ).close()
        return True
    except OSError:
        return False


def _load_pretrained(src: str, trust_remote_code: bool, torch_dtype):
    """(processor, model) from a folder or the local hub cache, else the hub if it is reachable."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    def attempt(local_only: bool):
        kw = {"trust_remote_code": trust_remote_code, "local_files_only": local_only}
        processor = AutoProcessor.from_pretrained(src, **kw)
        model = AutoModelForImageTextToText.from_pretrained(src, dtype=torch_dtype, **kw)
        return processor, model

    try:
        return attempt(True)
    except Exception as e:  # transformers raises many types; the user needs one line
        if Path(src).is_dir():
            raise BackendError(f"cannot load model {src!r}: {_first_line(e)}") from e
        if not _hub_reachable():
            raise BackendError(
                f"model {src!r} is not a local folder, not in the Hugging Face cache, and the hub is "
                f"unreachable ({_first_line(e)})"
            ) from e
    try:
        return attempt(False)
    except Exception as e:
        raise BackendError(f"cannot load model {src!r}: {_first_line(e)}") from e


def _cached_snapshot(hub_id: str) -> Path | None:
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(hub_id, local_files_only=True))
    except Exception:  # not cached as a plain snapshot: fall back to hashing the weights in memory
        return None


# ----------------------------------------------------------------------------------------------
# fake
def _uniform(*parts: Any) -> float:
    h = hashlib.sha256("\x1e".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") / 2.0**64


def _fake_input_size(family: str, size: tuple[int, int]) -> tuple[int, int]:
    if family != "qwen2_5_vl":
        return size
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize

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
    ``mix`` exactly). Everything derives from sha256 of (seed, sample text, k): reruns are
    identical, and temperature 0 returns k copies of answer 0. Answers are written in ``family``'s
    convention, so the adapter and parser paths are the real ones.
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

    def sample(self, requests: Sequence[Request], k: int, gen: GenConfig) -> list[list[Completion]]:
        out = []
        for r in requests:
            group = []
            for j in range(k):
                kk = 0 if gen.temperature == 0 else j
                kind, text = self._answer(r, kk, gen.seed)
                lo, hi = {"good": (0.05, 0.4), "noisy": (0.4, 1.5), "malformed": (1.5, 3.5)}[kind]
                mean = -(lo + (hi - lo) * _uniform("lp", self.seed, gen.seed, r.seed_text(), kk))
                ids = tuple(text.encode("utf-8"))  # the fake's "tokens" are the answer's bytes
                insize = _fake_input_size(self.family, r.size)
                group.append(make_completion(self.adapter, r, text, ids, [mean] * len(ids), insize))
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


# ----------------------------------------------------------------------------------------------
def load_backend(
    spec: str,
    *,
    trust_remote_code: bool = False,
    device: str = "auto",
    dtype: str = "auto",
    batch_size: int = 8,
) -> Backend:
    """Resolve a ``--model`` value (see the module docstring) into a backend."""
    spec = str(spec).strip()
    if spec == "fake" or spec.startswith("fake:"):
        family = spec.partition(":")[2] or "generic"
        try:
            return FakeBackend(family=family)
        except ValueError as e:
            raise BackendError(str(e)) from None
    kw = dict(trust_remote_code=trust_remote_code, device=device, dtype=dtype, batch_size=batch_size)
    if spec in EMBEDDED_HOW:
        folder = embedded_folder(spec)
        if not (folder / "config.json").is_file():
            raise BackendError(
                f"the embedded {spec} model is missing ({folder}): build it with {EMBEDDED_HOW[spec]}"
            )
        return TransformersBackend.from_pretrained(folder, name=spec, **kw)
    path = Path(os.path.expanduser(spec))
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise BackendError(f"model folder {spec} has no config.json")
        return TransformersBackend.from_pretrained(path, name=spec, **kw)
    if (
        path.exists()
        or spec.startswith((".", "/", "~"))
        or spec.count("/") > 1
        or os.sep in spec.replace("/", "")
    ):
        raise BackendError(f"model folder not found: {spec}")
    return TransformersBackend.from_pretrained(spec, name=spec, **kw)
