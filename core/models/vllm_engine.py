"""The vLLM engine of `curate score --engine vllm` and `train eval --engine vllm`.

vLLM pins its own torch and an older transformers than the project's, so it cannot live in
``.venv``: it gets its own environment (``make vllm-env`` -> ``.venv-vllm``), and this file runs on
both sides of a pipe.

- ``VLLMBackend`` (the project's process, ``.venv``) implements the ``Backend`` protocol exactly as
  ``TransformersBackend`` does: the checkpoint's own processor builds each prompt with the family
  adapter's messages and the chat template, and tokenizes it; answers come back as token ids and
  raw-policy log-probs, are decoded with the same tokenizer and returned as the same raw
  ``Completion`` (scored by ``core.rewards.score_answer``), so score/eval code, tables, parts,
  resume and rank sharding are unchanged.
- The worker (``.venv-vllm/bin/python core/models/vllm_engine.py serve``) holds one in-process
  ``vllm.LLM`` and only generates: token ids in, token ids and log-probs out. Its half of this file
  imports nothing but the standard library, PIL and vllm (it never imports ``curate``), so the two
  transformers versions never meet in one interpreter. That is why the project's own modules are
  imported inside the project-side functions, not at the top of this file.

Protocol: one JSON object per line each way, over the worker's stdin/stdout. A request line may
announce ``payload`` bytes that follow it raw (the images, RGB, row-major, in request order).
The worker answers every line with ``{"ok": true, ...}`` or ``{"error": "one line"}``. It exits on
EOF, on ``{"op": "close"}``, or when its parent dies (a killed `curate score` leaves no worker).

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

Also here: ``patch_torchvision`` (a step of ``make vllm-env``: PyPI's torchvision beside the CPU
torch build needs two meta registrations guarded) and ``load_engine`` (``--engine`` -> backend).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

ENGINES = ("transformers", "vllm")
PROTOCOL = 1
REPO = Path(__file__).resolve().parents[2]
VENV = REPO / ".venv-vllm"
PYTHON_ENV = "CURATE_VLLM_PYTHON"  # another interpreter that has vllm (instead of .venv-vllm)
INSTALL_HINT = "run `make vllm-env` (builds .venv-vllm, a few minutes; see docs/vllm.md)"
SUPPRESS_BIAS = -100.0  # vLLM clamps logit_bias to [-100, 100]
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
            [str(python), str(Path(__file__).resolve()), "serve", json.dumps(options)],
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
        from core.models.protocol import BackendError, Completion, request_seed

        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        if gen.temperature > MAX_TEMPERATURE:
            raise BackendError(
                f"--engine vllm samples at --temperature 0 to 2 (vLLM's range), not {gen.temperature}"
            )
        out = []
        for sl in self._chunks(len(requests)):
            chunk = list(requests[sl])
            prompts, images, sizes = self.prepare(chunk)
            rows, payload = self._pack(prompts, images)
            for row, r in zip(rows, chunk, strict=True):
                row["seed"] = request_seed(gen.seed, r) >> 2  # vLLM adds j < n to it per answer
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
            for answers, size in zip(reply["outputs"], sizes, strict=True):
                group = []
                for a in answers:
                    ids, fin = a["ids"], bool(a["finished"])
                    text = self.tokenizer.decode(ids[:-1] if fin and ids else ids, skip_special_tokens=False)
                    group.append(Completion.of(text, ids, a["logprobs"], size, fin))
                out.append(group)
        return out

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


# ==============================================================================================
# the worker's side (.venv-vllm): standard library, PIL and vllm only
def _serve(options: dict) -> int:
    import threading
    import time

    # The protocol owns the real stdout; everything else printed (vLLM's logs) goes to stderr.
    out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inp = sys.stdin.buffer

    def send(msg: dict) -> None:
        out.write(json.dumps(msg).encode() + b"\n")

    parent = os.getppid()

    def watch_parent() -> None:  # a killed parent leaves no worker behind
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch_parent, daemon=True).start()
    try:
        t0 = time.perf_counter()
        import torch
        from vllm import LLM, SamplingParams

        llm, info = _build_llm(LLM, torch, options)
        info["load_s"] = round(time.perf_counter() - t0, 2)
    except Exception as e:  # vLLM raises many types; the user gets one line
        send({"error": _one_line(e)})
        return 1
    send({"ok": True, "protocol": PROTOCOL, **info})
    while True:
        line = inp.readline()
        if not line:
            return 0
        msg = json.loads(line)
        payload = inp.read(msg.get("payload", 0)) if msg.get("payload") else b""
        if msg.get("op") == "close":
            return 0
        try:
            images = _images(msg.get("requests", []), payload)
            if msg["op"] == "generate":
                send({"ok": True, "outputs": _generate(llm, SamplingParams, msg, images)})
            elif msg["op"] == "score":
                send({"ok": True, "logprobs": _score(llm, SamplingParams, msg, images)})
            else:
                send({"error": f"unknown op {msg.get('op')!r}"})
        except Exception as e:
            send({"error": _one_line(e)})


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0] if text else ''}"[:400]


def _build_llm(LLM, torch, o: dict):
    import vllm

    cuda = torch.cuda.is_available()
    dtype = o["dtype"] if o["dtype"] != "auto" else ("bfloat16" if cuda else "float32")
    tp = int(o["tensor_parallel_size"])
    kw = dict(
        model=o["model"],
        tokenizer=o["model"],
        trust_remote_code=bool(o["trust_remote_code"]),
        dtype=dtype,
        tensor_parallel_size=tp,
        distributed_executor_backend="uni" if tp == 1 else "mp",
        seed=0,
        limit_mm_per_prompt={"image": 1},
        generation_config="vllm",  # the checkpoint's sampling defaults must not leak in
        logprobs_mode="raw_logprobs",
        disable_log_stats=True,
    )
    if o.get("max_model_len"):
        kw["max_model_len"] = int(o["max_model_len"])
    if cuda:
        kw["gpu_memory_utilization"] = float(o["gpu_memory_utilization"])
    else:
        kw["enforce_eager"] = True  # compiling the graph costs a minute on a small CPU, for no gain here
        # A prompt prefilled over several steps rewinds its seeded generator, which CPU generators
        # cannot do ("CPU Generator does not use offset"): prefill every prompt in one step.
        kw["enable_chunked_prefill"] = False
        kw["max_num_batched_tokens"] = max(8192, int(o.get("max_model_len") or _max_positions(o["model"])))
    llm = LLM(**kw)
    return llm, {"vllm": vllm.__version__, "device": "cuda" if cuda else "cpu", "dtype": dtype}


def _max_positions(folder: str) -> int:
    """The checkpoint's context length (vLLM's default max_model_len), read from config.json."""
    cfg = json.loads((Path(folder) / "config.json").read_text())
    for c in (cfg.get("text_config") or {}, cfg.get("llm_config") or {}, cfg):
        if c.get("max_position_embeddings"):
            return int(c["max_position_embeddings"])
    return 0


def _images(rows: list[dict], payload: bytes) -> list:
    from PIL import Image

    images, at = [], 0
    for r in rows:
        w, h, n = r["image"]
        images.append(Image.frombytes("RGB", (w, h), payload[at : at + n]))
        at += n
    if at != len(payload):
        raise ValueError(f"payload has {len(payload)} bytes, the images {at}")
    return images


def _generate(llm, SamplingParams, msg: dict, images: list) -> list[list[dict]]:
    bias = {int(t): SUPPRESS_BIAS for t in msg["suppress"]}
    greedy = float(msg["temperature"]) == 0.0
    n = 1 if greedy else int(msg["n"])  # vLLM refuses n > 1 for greedy: its n answers are one answer
    prompts, params = [], []
    for r, im in zip(msg["requests"], images, strict=True):
        prompts.append({"prompt_token_ids": r["prompt_token_ids"], "multi_modal_data": {"image": im}})
        params.append(
            SamplingParams(
                n=n,
                temperature=float(msg["temperature"]),
                top_p=float(msg["top_p"]),
                max_tokens=int(msg["max_tokens"]),
                seed=int(r["seed"]),
                logprobs=0,  # the sampled token's own log-prob
                logit_bias=bias or None,
                ignore_eos=True,  # stop exactly at the ids given (the transformers engine's EOS ids)
                stop_token_ids=[int(t) for t in msg["stop"]],
                detokenize=False,  # the project's tokenizer decodes
            )
        )
    results = llm.generate(prompts, params, use_tqdm=False)
    stop = {int(t) for t in msg["stop"]}
    outputs = []
    for res in results:
        answers = []
        for c in sorted(res.outputs, key=lambda c: c.index):
            ids = [int(t) for t in c.token_ids]
            lps = [float(d[t].logprob) for t, d in zip(ids, c.logprobs, strict=True)]
            answers.append({"ids": ids, "logprobs": lps, "finished": bool(ids) and ids[-1] in stop})
        outputs.append(answers * int(msg["n"]) if greedy else answers)
    return outputs


def _score(llm, SamplingParams, msg: dict, images: list) -> list[list[list[float]]]:
    prompts, spans = [], []
    for r, im in zip(msg["requests"], images, strict=True):
        for a in r["answers"]:
            ids = r["prompt_token_ids"] + [int(t) for t in a]
            prompts.append({"prompt_token_ids": ids, "multi_modal_data": {"image": im}})
            spans.append(len(a))
    params = SamplingParams(max_tokens=1, temperature=0.0, prompt_logprobs=0, detokenize=False)
    results = llm.generate(prompts, params, use_tqdm=False)
    flat = []
    for res, n in zip(results, spans, strict=True):
        ids = res.prompt_token_ids[-n:]
        flat.append([float(d[t].logprob) for t, d in zip(ids, res.prompt_logprobs[-n:], strict=True)])
    out, at = [], 0
    for r in msg["requests"]:
        out.append(flat[at : at + len(r["answers"])])
        at += len(r["answers"])
    return out


# ----------------------------------------------------------------------------------------------
# make vllm-env
def patch_torchvision() -> str:
    """Guard torchvision's ``nms``/``qnms`` fake registrations like its other meta registrations.

    PyPI's torchvision (a CUDA build) beside the CPU build of torch has no compiled ops, and these
    two registrations, unlike the file's others, assume them: ``import torchvision`` fails with
    "operator torchvision::nms does not exist". Idempotent; located without importing torchvision.
    """
    import importlib.util

    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return "torchvision is not installed: nothing to patch"
    path = Path(next(iter(spec.submodule_search_locations))) / "_meta_registrations.py"
    text = path.read_text()
    done = 0
    for op in ("nms", "qnms"):
        old = f'@torch.library.register_fake("torchvision::{op}")'
        new = f'@(torch.library.register_fake("torchvision::{op}") if torchvision.extension._has_ops() else (lambda f: f))'
        if new.split(" else ")[0] in text:  # guarded before
            continue
        if text.count(old) != 1:
            raise SystemExit(
                f"{path}: no single registration of torchvision::{op} to guard (a new torchvision?)"
            )
        text = text.replace(old, new)
        done += 1
    if done:
        path.write_text(text)
    return f"{path}: {done} registration(s) guarded" if done else f"{path}: already guarded"


def main(argv: list[str]) -> int:
    cmd = argv[0] if argv else ""
    if cmd == "serve" and len(argv) == 2:
        return _serve(json.loads(argv[1]))
    if cmd == "patch-torchvision":
        print(patch_torchvision())
        return 0
    if cmd == "check":  # the environment imports vllm's engine (what `make vllm-env` ends with)
        import torchvision  # noqa: F401  (InternVL's image processor needs it)
        import vllm
        from vllm import LLM  # noqa: F401

        print(f"vllm {vllm.__version__} imports")
        return 0
    print("usage: vllm_engine.py serve OPTIONS_JSON | patch-torchvision | check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
