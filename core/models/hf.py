"""``TransformersBackend``: a ``transformers`` image-text-to-text checkpoint behind the ``Backend``
protocol, loaded from a folder or the local Hugging Face cache.

Remote code is never run unless the user passes ``trust_remote_code=True`` themselves. torch and
transformers are imported inside the functions that use them, and so is ``core.models.sampling``
(it imports torch): loading the package for the fake backend stays cheap.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from core.models.adapters import PROMPT_VERSION, family_of, get_adapter, vision_token_ids
from core.models.fingerprint import fingerprint_dir, fingerprint_model
from core.models.protocol import BackendError, Completion, GenConfig, Request, request_seed


class TransformersBackend:
    """A ``transformers`` image-text-to-text model with its processor.

    Requests are processed in chunks of ``batch_size`` prompts; each chunk samples ``n_samples`` answers per
    prompt with ``sampling.sample`` (one prefill per prompt, shared by its answers).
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
        if str(dev) == "cpu":
            cpu_threads()
        src = str(path_or_hub_id)
        processor, model = _load_pretrained(src, trust_remote_code, torch_dtype)
        model = model.to(dev)
        folder = Path(src) if Path(src).is_dir() else cached_snapshot(src)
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
    def sample(self, requests: Sequence[Request], n_samples: int, gen: GenConfig) -> list[list[Completion]]:
        import torch

        from core.models.sampling import sample  # imports torch: not at the module's top

        out: list[list[Completion]] = []
        for sl in self._chunks(len(requests)):
            chunk = list(requests[sl])
            inputs, sizes = self.prepare(chunk)
            gens = [torch.Generator(device=self.device).manual_seed(request_seed(gen.seed, r)) for r in chunk]
            roll = sample(
                self.model,
                inputs,
                n_samples,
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
            for b in range(len(chunk)):
                group = []
                for g in range(n_samples):
                    i = b * n_samples + g
                    text = self.decode(ids[i], fin[i])
                    group.append(Completion.of(text, ids[i], lps[i], sizes[b], fin[i]))
                out.append(group)
        return out

    def decode(self, ids: Sequence[int], finished: bool) -> str:
        """An answer's text from its token ids (the final EOS of a finished answer dropped)."""
        return self.tokenizer.decode(ids[:-1] if finished and ids else ids, skip_special_tokens=False)

    def encode_answers(self, answers: Sequence[str]) -> list[list[int]]:
        """Token ids of complete answers: the text's tokens then EOS, as a sampled answer ends."""
        eos = self.eos_ids[0]
        return [self.tokenizer(a, add_special_tokens=False)["input_ids"] + [eos] for a in answers]

    def logprobs(self, requests: Sequence[Request], answers: Sequence[Sequence[str]]) -> list[list[float]]:
        import torch

        from core.models.sampling import completion_logprobs  # imports torch: not at the top

        if len(answers) != len(requests):
            raise ValueError(f"{len(answers)} answer lists for {len(requests)} requests")
        result: list[list[float]] = [[] for _ in requests]
        # Prompts with the same number of answers share a batch (completion_logprobs takes one group
        # size for every prompt).
        by_size: dict[int, list[int]] = {}
        for i, a in enumerate(answers):
            if len(a):
                by_size.setdefault(len(a), []).append(i)
        for group_size, idx in by_size.items():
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
                    lp = completion_logprobs(
                        self.model, inputs, ids.to(self.device), mask.to(self.device), group_size
                    )
                means = (lp.sum(-1) / mask.to(lp.device).sum(-1)).tolist()
                for n, i in enumerate(sel):
                    result[i] = [float(x) for x in means[n * group_size : (n + 1) * group_size]]
        return result


def cpu_threads() -> int:
    """Run torch's CPU ops on at most as many threads as there are idle cores, and return that.

    torch starts one thread per core; on a machine where other jobs hold cores, every op then waits
    for a thread that has no core (scoring 16 samples with the embedded base model on a 2-core CPU
    running one other job: 36-40 s on 2 threads, 5-7 s on 1). Idle cores = cores - the load average
    of the last minute, as `make -l` reads it. ``OMP_NUM_THREADS`` set by the user is kept."""
    import torch

    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    try:
        idle = len(os.sched_getaffinity(0)) - os.getloadavg()[0]
    except (AttributeError, OSError):  # not Linux: leave torch's choice
        return torch.get_num_threads()
    n = max(1, min(torch.get_num_threads(), round(idle)))
    if n < torch.get_num_threads():
        torch.set_num_threads(n)
    return n


def first_line(e: BaseException) -> str:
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
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # "Loading weights" bars: the commands say what loads

    def attempt(local_only: bool):
        kw = {"trust_remote_code": trust_remote_code, "local_files_only": local_only}
        processor = AutoProcessor.from_pretrained(src, **kw)
        model = AutoModelForImageTextToText.from_pretrained(src, dtype=torch_dtype, **kw)
        return processor, model

    try:
        return attempt(True)
    except Exception as e:  # transformers raises many types; the user needs one line
        if Path(src).is_dir():
            raise BackendError(f"cannot load model {src!r}: {first_line(e)}") from e
        if not _hub_reachable():
            raise BackendError(
                f"model {src!r} is not a local folder, not in the Hugging Face cache, and the hub is "
                f"unreachable ({first_line(e)})"
            ) from e
    try:
        return attempt(False)
    except Exception as e:
        raise BackendError(f"cannot load model {src!r}: {first_line(e)}") from e


def cached_snapshot(hub_id: str) -> Path | None:
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(hub_id, local_files_only=True))
    except Exception:  # not cached as a plain snapshot: fall back to hashing the weights in memory
        return None
