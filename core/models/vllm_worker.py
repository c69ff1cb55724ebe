"""The vLLM engine's worker: runs in ``.venv-vllm`` (``.venv-vllm/bin/python
core/models/vllm_worker.py serve OPTIONS_JSON``), holds one in-process ``vllm.LLM`` and only
generates: token ids in, token ids and log-probs out, one JSON line per message over stdin/stdout
(the protocol: ``core/models/vllm_engine.py``, the project's side); under ``train run --engine vllm``
it also loads the trainer's weights after each step (``load_weights``). It imports nothing
but the standard library, PIL and vllm, never the project, so the two transformers versions never
meet in one interpreter; the project's side imports only its constants.

Also here, as steps of ``make vllm-env``: ``patch-torchvision`` (PyPI's torchvision beside the CPU
torch build needs two meta registrations guarded) and ``check`` (vllm's engine imports).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

PROTOCOL = 2  # the pipe protocol's version: both sides must agree (2: load_weights, logprobs_mode)
SUPPRESS_BIAS = -100.0  # vLLM clamps logit_bias to [-100, 100]
# raw: log_softmax of the logits at temperature 1 (scoring's); processed: of the distribution drawn
# from, after logit_bias and temperature (GRPO's sampler log-probs, against the trainer's logits / T)
LOGPROBS_MODES = ("raw_logprobs", "processed_logprobs")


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
            elif msg["op"] == "load_weights":
                send({"ok": True, **_load_weights(llm, msg["path"])})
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
    mode = o.get("logprobs_mode") or "raw_logprobs"
    if mode not in LOGPROBS_MODES:
        raise ValueError(f"logprobs_mode {mode!r}: choose one of {', '.join(LOGPROBS_MODES)}")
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
        logprobs_mode=mode,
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
    info = {
        "vllm": vllm.__version__,
        "device": "cuda" if cuda else "cpu",
        "dtype": dtype,
        "logprobs_mode": mode,
    }
    return llm, info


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


def _load_weights(llm, path: str) -> dict:
    """Load the weights of a safetensors file, or of every one in a folder (checkpoint names, as
    ``save_pretrained`` writes them), into the running engine, in place; then drop what the old
    weights computed (cached KV blocks of prompts, the vision tower's embeddings). Answers once done."""
    import time

    t0 = time.perf_counter()
    where = Path(path)
    files = sorted(str(f) for f in where.glob("*.safetensors")) if where.is_dir() else [str(where)]
    if not files or not all(Path(f).is_file() for f in files):
        raise FileNotFoundError(f"no safetensors weights at {path}")
    counts = llm.collective_rpc(_reload_weights, args=(files,))  # every worker (tensor-parallel shard)
    if not llm.reset_prefix_cache():  # refused while requests run: its blocks would be stale
        raise RuntimeError("the prefix cache could not be reset after loading the weights")
    llm.llm_engine.reset_encoder_cache()  # the scheduler's record and the runner's store together
    llm.reset_mm_cache()
    return {"tensors": int(counts[0]), "load_s": round(time.perf_counter() - t0, 3)}


def _reload_weights(worker, files: list[str]) -> int:
    """Run inside a vLLM worker: ``reload_weights`` (vLLM's in-place reload: the model's own
    ``load_weights`` name mapping and post-processing) from the files' tensors; their count."""
    from vllm.model_executor.model_loader.weight_utils import safetensors_weights_iterator

    seen = [0]

    def tensors():
        for item in safetensors_weights_iterator(files, False):
            seen[0] += 1
            yield item

    worker.reload_weights(weights_iterator=tensors())
    return seen[0]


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
    print("usage: vllm_worker.py serve OPTIONS_JSON | patch-torchvision | check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
