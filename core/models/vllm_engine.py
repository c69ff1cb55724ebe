"""The vLLM engine of `curate score --engine vllm` and `train eval --engine vllm` (and the worker
behind `train run --engine vllm`'s rollouts: train/vllm_rollout.py).

vLLM pins its own torch and an older transformers than the project's, so it cannot live in
``.venv``: it gets its own environment (``make vllm-env`` -> ``.venv-vllm``) and a worker process
there, on the other side of a pipe.

- ``VLLMBackend`` (the project's process, ``.venv``) implements the ``Backend`` protocol exactly as
  ``TransformersBackend`` does: the checkpoint's own processor builds each prompt with the family
  adapter's messages and the chat template, and tokenizes it; answers come back as token ids and
  raw-policy log-probs, are decoded with the same tokenizer and returned as the same raw
  ``Completion`` (scored by ``core.rewards.score_answer``), so score/eval code, tables, parts,
  resume and rank sharding are unchanged.
- The worker (``core/models/vllm_worker.py``, run by ``.venv-vllm/bin/python ... serve``) holds
  one in-process ``vllm.LLM`` and only generates: token ids in, token ids and log-probs out. It
  imports nothing but the standard library, PIL and vllm, so the two transformers versions never
  meet in one interpreter.

Protocol: one JSON object per line each way, over the worker's stdin/stdout. A request line may
announce ``payload`` bytes that follow it raw (the images, RGB, row-major, in request order).
The worker answers every line with ``{"ok": true, ...}`` or ``{"error": "one line"}``. Ops:
``generate``, ``score``, and ``load_weights`` (``path``: a safetensors file or a folder of them, loaded
in place into the running engine; answered once loaded). It exits on EOF, on ``{"op": "close"}``, or
when its parent dies (a killed `curate score` leaves no worker).

What the engine guarantees, with the transformers engine's meaning:
- an answer depends only on the run seed and the sample: each request carries
  ``request_seed(seed, request)`` as its vLLM seed (vLLM gives answer j of n the seed + j);
- ``mean_logprob`` is the mean raw-policy log-prob of the sampled tokens (vLLM's
  ``logprobs_mode="raw_logprobs"``: log_softmax of the logits at temperature 1 before any
  processing), the EOS token included;
- image-placeholder tokens are suppressed with ``logit_bias`` -100 (vLLM's clamp; a suppressed
  token is below e^-100 of the top token, which in float32 never gets sampled);
- ``--temperature`` (0 = greedy), ``--top-p`` and ``--max-new-tokens`` are vLLM's ``temperature``,
  ``top_p`` and ``max_tokens``; decoding stops exactly at the checkpoint's EOS ids (``ignore_eos``
  with those ids as ``stop_token_ids``, the checkpoint's sampling defaults ignored).

Also here: ``load_engine`` (``--engine`` -> backend). ``make vllm-env``'s steps (``patch-torchvision``,
``check``) are the worker file's.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from core.models.vllm_worker import PROTOCOL

ENGINES = ("transformers", "vllm")
REPO = Path(__file__).resolve().parents[2]
VENV = REPO / ".venv-vllm"
WORKER = Path(__file__).resolve().with_name("vllm_worker.py")  # run by .venv-vllm's python
PYTHON_ENV = "CURATE_VLLM_PYTHON"  # another interpreter that has vllm (instead of .venv-vllm)
INSTALL_HINT = "run `make vllm-env` (builds .venv-vllm, a few minutes; see docs/vllm.md)"
MAX_TEMPERATURE = 2.0  # vLLM refuses a higher one
# A torchrun/accelerate rank's variables: vLLM would read them as its own distributed setup.
_LAUNCHER_VARS = (
    "RANK",
    "WORLD_SIZE",
    "LOCAL_RANK",
    "LOCAL_WORLD_SIZE",
    "GROUP_RANK",
    "GROUP_WORLD_SIZE",
    "ROLE_RANK",
    "ROLE_WORLD_SIZE",
    "MASTER_ADDR",
    "MASTER_PORT",
    "TORCHELASTIC_RUN_ID",
    "TORCHELASTIC_RESTART_COUNT",
    "TORCHELASTIC_MAX_RESTARTS",
    "ACCELERATE_MIXED_PRECISION",
    "ACCELERATE_USE_CPU",
)


# ==============================================================================================
# the project's side (.venv)
def load_engine(
    engine: str,
    spec: str,
    *,
    trust_remote_code: bool = False,
    batch_size: int = 8,
    tensor_parallel_size: int = 1,
):
    """The backend for ``--engine`` (``transformers``: ``load_backend``; ``vllm``: ``VLLMBackend``)."""
    from core.models.backend import load_backend
    from core.models.protocol import BackendError

    if engine == "transformers":
        if tensor_parallel_size != 1:
            raise BackendError("--tensor-parallel-size is an option of --engine vllm")
        return load_backend(spec, trust_remote_code=trust_remote_code, batch_size=batch_size)
    if engine == "vllm":
        folder, name = resolve_model(spec)
        return VLLMBackend(
            folder,
            name=name,
            trust_remote_code=trust_remote_code,
            batch_size=batch_size,
            tensor_parallel_size=tensor_parallel_size,
        )
    raise BackendError(f"unknown engine {engine!r} (choose {' or '.join(ENGINES)})")


def resolve_model(spec: str) -> tuple[Path, str]:
    """(checkpoint folder, name) for a ``--model`` value, resolved as ``load_backend`` resolves it;
    vLLM loads folders (hub ids from the cache)."""
    from core.models.backend import is_fake, model_source
    from core.models.hf import cached_snapshot
    from core.models.protocol import BackendError

    spec = str(spec).strip()
    if is_fake(spec):
        raise BackendError("the fake model has no vLLM engine: use --engine transformers with --model fake")
    src = model_source(spec)
    if isinstance(src, Path):
        return src.resolve(), spec
    snap = cached_snapshot(src)
    if snap is None:
        raise BackendError(f"model {spec!r} is not a local folder nor in the Hugging Face cache")
    return snap, spec


def worker_python() -> Path:
    """The interpreter of the vLLM environment, or a one-line BackendError saying how to build it."""
    from core.models.protocol import BackendError

    given = os.environ.get(PYTHON_ENV)
    py = Path(given) if given else VENV / "bin" / "python"
    if not py.is_file():
        where = f"{PYTHON_ENV}={given} does not exist" if given else f"{py} is missing"
        raise BackendError(f"--engine vllm needs vLLM in its own environment ({where}): {INSTALL_HINT}")
    return py


def _worker_devices(tensor_parallel_size: int) -> str | None:
    """CUDA_VISIBLE_DEVICES for this rank's worker under torchrun: GPUs [r*tp, (r+1)*tp)."""
    from core.models.protocol import BackendError

    local, per_node = int(os.environ.get("LOCAL_RANK", "0")), int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    if per_node <= 1:
        return None  # one process: vLLM sees what this process sees
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        devices = [d for d in visible.split(",") if d.strip()]
    else:
        import torch

        if not torch.cuda.is_available():
            return None  # gloo processes on the CPU: each worker runs on the CPU too
        devices = [str(i) for i in range(torch.cuda.device_count())]
    mine = devices[local * tensor_parallel_size : (local + 1) * tensor_parallel_size]
    if len(mine) < tensor_parallel_size:
        raise BackendError(
            f"rank {local} of {per_node} needs {tensor_parallel_size} GPU(s) but {len(devices)} are visible: "
            f"use --nproc_per_node {max(1, len(devices) // tensor_parallel_size)} with --tensor-parallel-size "
            f"{tensor_parallel_size}"
        )
    return ",".join(mine)


class _Worker:
    """The vLLM worker process and its pipe."""

    def __init__(self, python: Path, options: dict, env: dict[str, str]):
        import subprocess
        import tempfile

        self.log = tempfile.NamedTemporaryFile(prefix="curate-vllm-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [str(python), str(WORKER), "serve", json.dumps(options)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.log,
            env=env,
            cwd=str(REPO),
        )
        self.info = self._read()

    def _tail(self) -> str:
        try:
            lines = [ln.strip() for ln in Path(self.log.name).read_text(errors="replace").splitlines()]
        except OSError:
            return ""
        lines = [ln for ln in lines if ln and not ln.startswith(("WARNING", "INFO", "(", "Loading"))] or lines
        return lines[-1][:300] if lines else ""

    def _read(self) -> dict:
        from core.models.protocol import BackendError

        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            tail = self._tail()
            raise BackendError(
                f"the vLLM worker exited (code {self.proc.returncode}){': ' + tail if tail else ''} "
                f"(log: {self.log.name})"
            )
        msg = json.loads(line)
        if "error" in msg:
            raise BackendError(f"vLLM: {msg['error']}")
        return msg

    def call(self, msg: dict, payload: bytes = b"") -> dict:
        from core.models.protocol import BackendError

        try:
            self.proc.stdin.write(json.dumps({**msg, "payload": len(payload)}).encode() + b"\n")
            if payload:
                self.proc.stdin.write(payload)
            self.proc.stdin.flush()
        except BrokenPipeError:
            self.proc.wait()
            raise BackendError(f"the vLLM worker died: {self._tail()} (log: {self.log.name})") from None
        return self._read()

    def close(self) -> None:
        _stop(self.proc, self.log.name)


def _stop(proc, log_name: str) -> None:
    """Ask the worker to exit, then make sure it has; remove its log when all went well."""
    if proc.poll() is None:
        try:
            proc.stdin.write(b'{"op": "close", "payload": 0}\n')
            proc.stdin.flush()
            proc.stdin.close()
            proc.wait(timeout=30)
        except Exception:
            proc.kill()
            proc.wait()
    if proc.returncode == 0:
        Path(log_name).unlink(missing_ok=True)


class VLLMBackend:
    """``Backend`` over a vLLM worker; prompts, decoding and parsing as in ``TransformersBackend``.

    ``dtype="auto"``: bfloat16 on CUDA, float32 on CPU (the transformers engine's choice).
    ``kv_cache_gib``: the CPU build's KV cache (``VLLM_CPU_KVCACHE_SPACE``); on GPUs vLLM takes
    ``gpu_memory_utilization`` of the card. ``max_model_len``: None for the checkpoint's own.
    ``logprobs_mode``: ``raw_logprobs`` (scoring's, temperature 1) or ``processed_logprobs`` (those of
    the distribution sampled from: after the suppression bias and temperature; GRPO's sampler).
    """

    prompt_version: str
    engine = "vllm"

    def __init__(
        self,
        folder: str | Path,
        *,
        name: str | None = None,
        trust_remote_code: bool = False,
        batch_size: int = 8,
        tensor_parallel_size: int = 1,
        dtype: str = "auto",
        max_model_len: int | None = None,
        kv_cache_gib: int = 1,
        gpu_memory_utilization: float = 0.9,
        python: str | Path | None = None,
        logprobs_mode: str = "raw_logprobs",
    ):
        import weakref

        from core.models.adapters import PROMPT_VERSION, Adapter, family_of, get_adapter, vision_token_ids
        from core.models.fingerprint import fingerprint_dir
        from core.models.hf import first_line
        from core.models.protocol import BackendError

        if tensor_parallel_size < 1:
            raise BackendError(f"--tensor-parallel-size must be >= 1, got {tensor_parallel_size}")
        py = Path(python) if python else worker_python()
        folder = Path(folder)
        self.name = name or str(folder)
        self.prompt_version = PROMPT_VERSION
        self.batch_size = max(1, int(batch_size))
        try:
            from transformers import AutoConfig, AutoProcessor, GenerationConfig

            kw = {"trust_remote_code": trust_remote_code, "local_files_only": True}
            self.processor = AutoProcessor.from_pretrained(folder, **kw)
            config = AutoConfig.from_pretrained(folder, **kw)
            try:
                gen_config = GenerationConfig.from_pretrained(folder, **kw)
            except OSError:  # no generation_config.json: what the model's own config says
                gen_config = GenerationConfig.from_model_config(config)
        except Exception as e:  # transformers raises many types; the user needs one line
            raise BackendError(f"cannot load model {str(folder)!r}: {first_line(e)}") from e
        self.tokenizer = getattr(self.processor, "tokenizer", self.processor)
        self.family = family_of(getattr(config, "model_type", None))
        self.adapter = get_adapter(self.family)
        self._needs_image_sizes = type(self.adapter).input_sizes is not Adapter.input_sizes
        self.fingerprint = fingerprint_dir(folder)
        self.suppress_ids = vision_token_ids(self.tokenizer, config)
        eos = gen_config.eos_token_id
        eos = eos if eos is not None else self.tokenizer.eos_token_id
        self.eos_ids = tuple(sorted({int(e) for e in (eos if isinstance(eos, list | tuple) else [eos])}))

        env = {k: v for k, v in os.environ.items() if k not in _LAUNCHER_VARS}
        devices = _worker_devices(tensor_parallel_size)
        if devices is not None:
            env["CUDA_VISIBLE_DEVICES"] = devices
        env.setdefault("VLLM_CPU_KVCACHE_SPACE", str(kv_cache_gib))
        env.update(VLLM_ENABLE_V1_MULTIPROCESSING="0", PYTHONUNBUFFERED="1", TOKENIZERS_PARALLELISM="false")
        env.setdefault("VLLM_LOGGING_LEVEL", "WARNING")
        # In-process engine: vLLM's CPU default would reserve a core for a scheduler process and bind
        # one OpenMP thread per remaining core (1 of 2 here); let torch use every core instead.
        env.setdefault("VLLM_CPU_OMP_THREADS_BIND", "nobind")
        env.setdefault("HF_HUB_OFFLINE", "1")
        env.pop("PYTHONPATH", None)  # the worker must not see .venv's packages
        options = dict(
            protocol=PROTOCOL,
            model=str(folder),
            trust_remote_code=trust_remote_code,
            dtype=dtype,
            tensor_parallel_size=tensor_parallel_size,
            max_model_len=max_model_len,
            gpu_memory_utilization=gpu_memory_utilization,
            logprobs_mode=logprobs_mode,
        )
        self._worker = _Worker(py, options, env)
        self._finalizer = weakref.finalize(self, _stop, self._worker.proc, self._worker.log.name)
        self.info = self._worker.info  # vllm version, device, dtype, seconds to load

    def close(self) -> None:
        """Stop the worker (also done when the backend is collected or the process exits)."""
        self._finalizer()

    # ---- inputs ---------------------------------------------------------------------------------
    def prepare(self, requests):
        """(prompt token ids, RGB images at the request's size, input size) per request."""
        from core.models.protocol import BackendError

        ids, images = [], []
        for r in requests:
            if r.image is None:
                raise BackendError(f"request {r.key or r.prompt_text!r} has no image")
            im = r.image.convert("RGB") if r.image.mode != "RGB" else r.image
            if im.size != r.size:
                im = im.resize(r.size)  # boxes refer to (width, height): the model sees that geometry
            images.append(im)
            msgs = self.adapter.build_messages(r.task, r.prompt_text, r.category)
            text = self.processor.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)
            # tokenized as the transformers processor does; vLLM expands the image placeholder
            ids.append([int(t) for t in self.tokenizer(text)["input_ids"]])
        inputs = None
        if self._needs_image_sizes:  # Qwen2.5-VL: the resized input's size, from the processor
            inputs = self.processor.image_processor(images=images, return_tensors="np")
        sizes = self.adapter.input_sizes(inputs, self.processor, [r.size for r in requests])
        return ids, images, sizes

    @staticmethod
    def _pack(prompts, images) -> tuple[list[dict], bytes]:
        rows, blobs = [], []
        for p, im in zip(prompts, images, strict=True):
            data = im.tobytes()
            rows.append({"prompt_token_ids": p, "image": [im.width, im.height, len(data)]})
            blobs.append(data)
        return rows, b"".join(blobs)

    def _chunks(self, n: int):
        for i in range(0, n, self.batch_size):
            yield slice(i, min(n, i + self.batch_size))

    # ---- protocol -------------------------------------------------------------------------------
    def sample(self, requests, n_samples: int, gen):
        from core.models.protocol import Completion

        out = []
        for answers, size in self.generate(requests, n_samples, gen):
            group = []
            for a in answers:
                ids, fin = a["ids"], bool(a["finished"])
                text = self.tokenizer.decode(ids[:-1] if fin and ids else ids, skip_special_tokens=False)
                group.append(Completion.of(text, ids, a["logprobs"], size, fin))
            out.append(group)
        return out

    def generate(self, requests, n_samples: int, gen, seeds=None):
        """Per request (its ``n_samples`` answers as ``{"ids", "logprobs", "finished"}``, its input
        size). ``seeds``: one per request (default ``request_seed(gen.seed, request)``), 63 bits."""
        from core.models.protocol import BackendError, request_seed

        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        if gen.temperature > MAX_TEMPERATURE:
            raise BackendError(
                f"--engine vllm samples at --temperature 0 to 2 (vLLM's range), not {gen.temperature}"
            )
        if seeds is None:
            seeds = [request_seed(gen.seed, r) for r in requests]
        if len(seeds) != len(requests):
            raise ValueError(f"{len(seeds)} seeds for {len(requests)} requests")
        out = []
        for sl in self._chunks(len(requests)):
            chunk = list(requests[sl])
            prompts, images, sizes = self.prepare(chunk)
            rows, payload = self._pack(prompts, images)
            for row, seed in zip(rows, seeds[sl], strict=True):
                row["seed"] = int(seed) >> 2  # vLLM adds j < n to it per answer
            reply = self._worker.call(
                dict(
                    op="generate",
                    requests=rows,
                    n=n_samples,
                    temperature=gen.temperature,
                    top_p=gen.top_p,
                    max_tokens=gen.max_new_tokens,
                    suppress=list(self.suppress_ids),
                    stop=list(self.eos_ids),
                ),
                payload,
            )
            out.extend(zip(reply["outputs"], sizes, strict=True))
        return out

    def load_weights(self, path: str | Path) -> dict:
        """Load new weights into the running engine (a safetensors file or a folder of them, in
        checkpoint names); returns once loaded, with the tensor count and the seconds it took."""
        return self._worker.call(dict(op="load_weights", path=str(path)))

    def encode_answers(self, answers) -> list[list[int]]:
        """Token ids of complete answers: the text's tokens then EOS, as a sampled answer ends."""
        eos = self.eos_ids[0]
        return [self.tokenizer(a, add_special_tokens=False)["input_ids"] + [eos] for a in answers]

    def logprobs(self, requests, answers) -> list[list[float]]:
        """Mean raw-policy log-prob of each given answer (teacher-forced: vLLM's prompt log-probs)."""
        if len(answers) != len(requests):
            raise ValueError(f"{len(answers)} answer lists for {len(requests)} requests")
        result: list[list[float]] = [[] for _ in requests]
        todo = [i for i, a in enumerate(answers) if len(a)]
        for sl in self._chunks(len(todo)):
            sel = todo[sl]
            prompts, images, _ = self.prepare([requests[i] for i in sel])
            rows, payload = self._pack(prompts, images)
            for row, i in zip(rows, sel, strict=True):
                row["answers"] = self.encode_answers(answers[i])
            reply = self._worker.call(dict(op="score", requests=rows), payload)
            for i, lps in zip(sel, reply["logprobs"], strict=True):
                result[i] = [float(sum(x) / len(x)) for x in lps]
        return result
