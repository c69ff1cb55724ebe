"""`train run --engine vllm`: the rollouts of GRPO drawn by a vLLM worker, the trainer's weights
pushed into it after each optimizer step (docs/scale-out.md, "vLLM rollouts inside GRPO").

- ``VLLMRollout.generate``: the G answers of each prompt, seeded per prompt as the transformers
  engine is (``generation_seed``), as a ``core.models.sampling.Rollout`` whose ``logprobs`` are the
  sampler's own (vLLM's ``processed_logprobs``: after the suppression bias and the temperature, the
  distribution it drew from, to set against the trainer's logits / temperature).
- ``VLLMRollout.sync``: the full state dict (FSDP: gathered to process 0, as the final model is) in
  the worker's dtype, written by process 0 with ``save_pretrained`` (checkpoint names, which vLLM's
  loader maps) into a folder of the run's own temporary directory (``.tmp`` then renamed), then every
  process's worker loads it in place and answers once loaded.
- ``mismatch_metrics``: the step's ``is_clipped`` (the share of tokens, or answers, whose weight the
  cap cut) and the mean / max |trainer - sampler| log-prob per token, over every process.

The correction itself is in ``train.grpo.batch_loss`` (``losses.sampling_correction`` into
``grpo_loss(is_ratio=...)``); the trainer's own forward gives every batch's old log-probs.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from pathlib import Path

import torch

from core.models.protocol import BackendError, GenConfig
from core.models.sampling import Rollout
from train import losses
from train.rollout import agree

SYNC_DIR_ENV = "CURATE_VLLM_SYNC_DIR"  # where the weights travel (default /dev/shm when it has room)


def _broadcast(acc, value):
    if acc is None or acc.num_processes == 1:
        return value
    from accelerate.utils import broadcast_object_list

    box = [value]
    broadcast_object_list(box, from_process=0)
    return box[0]


def _sync_root(nbytes: int) -> str | None:
    """``CURATE_VLLM_SYNC_DIR``, else ``/dev/shm`` when it can hold two copies, else the temp dir."""
    given = os.environ.get(SYNC_DIR_ENV)
    if given:
        return given
    shm = Path("/dev/shm")
    try:
        if shm.is_dir() and os.access(shm, os.W_OK) and shutil.disk_usage(shm).free > 2 * nbytes:
            return str(shm)
    except OSError:
        pass
    return None


class VLLMRollout:
    """One vLLM worker of this process, sampling with the trainer's latest weights."""

    def __init__(self, cfg, pad_id: int, run_id: str = "run", acc=None):
        from core.models.vllm_engine import VLLMBackend, resolve_model

        folder, name = resolve_model(cfg.model)  # the start model; a resumed run syncs at once
        self.pad_id = int(pad_id)
        self.run_id = run_id
        self.engine = VLLMBackend(
            folder,
            name=name,
            trust_remote_code=cfg.trust_remote_code,
            batch_size=cfg.prompts_per_rollout,  # one worker call per rollout
            logprobs_mode="processed_logprobs",
            gpu_memory_utilization=cfg.vllm_gpu_memory,
        )
        self.dtype = getattr(torch, self.engine.info["dtype"])
        self.dir: Path | None = None  # the run's sync folder, made at the first sync
        self.loaded: Path | None = None  # the weights the worker holds (None: the start model's)
        self.syncs = 0
        self._cleanup = None

    # ---- rollouts -------------------------------------------------------------------------------
    def generate(self, requests, seeds, group_size: int, max_new_tokens: int, temperature: float, device):
        """The sampler's ``Rollout`` of ``group_size`` answers per request (rows prompt-major, padded
        with the trainer's pad id); ``seeds``: one per request (``generation_seed``)."""
        gen = GenConfig(max_new_tokens=max_new_tokens, temperature=temperature, top_p=1.0)
        groups = self.engine.generate(requests, group_size, gen, seeds=seeds)
        answers = [a for group, _ in groups for a in group]
        width = max([len(a["ids"]) for a in answers] + [1])
        tokens = torch.full((len(answers), width), self.pad_id, dtype=torch.long)
        logprobs = torch.zeros((len(answers), width), dtype=torch.float32)
        mask = torch.zeros((len(answers), width), dtype=torch.bool)
        for i, a in enumerate(answers):
            n = len(a["ids"])
            tokens[i, :n] = torch.tensor(a["ids"], dtype=torch.long)
            logprobs[i, :n] = torch.tensor(a["logprobs"], dtype=torch.float32)
            mask[i, :n] = True
        finished = torch.tensor([bool(a["finished"]) for a in answers], dtype=torch.bool)
        return Rollout(
            tokens.to(device),
            logprobs.to(device),
            mask.to(device),
            finished.to(device),
            group_size,
            tuple(self.engine.eos_ids),
        )

    # ---- weights --------------------------------------------------------------------------------
    def sync(self, acc, wrapped) -> dict:
        """Every process calls it: the model's full weights into every process's worker. Raises
        ``BackendError`` on every process when any process failed."""
        self.syncs += 1
        name = f"weights-{self.syncs:06d}"
        sd = acc.get_state_dict(wrapped)  # FSDP: a collective (full tensors on process 0, {} elsewhere)
        error, target = None, None
        if acc.is_main_process:
            try:
                target = str(self._write(acc.unwrap_model(wrapped), sd, name))
            except OSError as e:
                error = f"cannot write the weights for the vLLM worker: {e}"
        del sd
        target = _broadcast(acc, target)
        acc.wait_for_everyone()  # the folder is in place before any worker reads it
        info: dict = {}
        if error is None and target is not None:
            try:
                info = self.engine.load_weights(target)
            except BackendError as e:
                error = str(e)
        if agree(acc, error is not None or target is None):
            raise BackendError(error or "the weights for the vLLM workers could not be written or loaded")
        self.loaded = Path(target)
        acc.wait_for_everyone()  # every worker has read it: process 0 may remove it at the next sync
        return info

    def _write(self, model, sd: dict, name: str) -> Path:
        """``save_pretrained`` into ``<dir>/<name>.tmp``, renamed to ``<dir>/<name>``; the previous
        folder (loaded by every worker, which holds it in memory) removed first."""
        if self.dir is None:
            nbytes = sum(v.numel() for v in sd.values()) * torch.finfo(self.dtype).bits // 8
            self.dir = Path(tempfile.mkdtemp(prefix=f"curate-vllm-{self.run_id}-", dir=_sync_root(nbytes)))
            self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.dir), True)
        if self.loaded is not None:
            shutil.rmtree(self.loaded, ignore_errors=True)
        final = self.dir / name
        tmp = final.with_name(name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        cast = {k: (v.to(self.dtype) if v.is_floating_point() else v) for k, v in sd.items()}
        model.save_pretrained(tmp, state_dict=cast, safe_serialization=True)
        os.replace(tmp, final)
        return final

    def close(self) -> None:
        """Stop the worker and remove the run's sync folder."""
        self.engine.close()
        if self._cleanup is not None:
            self._cleanup()


def mismatch_metrics(acc, batches, cfg) -> dict:
    """``is_clipped`` (share of real tokens, or of answers at ``is_level`` sequence, whose weight the
    cap cut), ``sampler_diff`` / ``sampler_diff_max`` (mean / max |trainer - sampler| log-prob per
    real token) over the step's batches of every process."""
    cut = units = diff = tokens = 0.0
    top = 0.0
    for b in batches:
        if b.sampler_logp is None or b.old_logp is None:
            continue
        _, share = losses.sampling_correction(b.old_logp, b.sampler_logp, b.mask, cfg.is_cap, cfg.is_level)
        n = float(b.mask.shape[0]) if cfg.is_level == "sequence" else float(b.mask.sum())
        cut, units = cut + share * n, units + n
        d = torch.where(b.mask, (b.old_logp - b.sampler_logp).abs(), torch.zeros_like(b.old_logp))
        diff, tokens = diff + float(d.sum()), tokens + float(b.mask.sum())
        top = max(top, float(d.max()) if d.numel() else 0.0)
    if acc is not None and acc.num_processes > 1:
        t = torch.tensor([cut, units, diff, tokens], dtype=torch.float64, device=acc.device)
        cut, units, diff, tokens = acc.reduce(t, reduction="sum").tolist()
        top = float(acc.gather(torch.tensor([top], dtype=torch.float64, device=acc.device)).max())
    return {
        "is_clipped": cut / units if units else 0.0,
        "sampler_diff": diff / tokens if tokens else 0.0,
        "sampler_diff_max": top,
    }
