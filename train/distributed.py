"""Sharded training for `train run` and `train sft`: FSDP2 through accelerate's FSDP plugin.

The accelerate config decides (``accelerate launch --config_file configs/accelerate/fsdp.yaml``):
``distributed_type: FSDP`` with ``fsdp_version: 2`` shards the policy's parameters, gradients and
AdamW state over the processes (``fully_shard`` on every decoder and vision block, as accelerate's
``TRANSFORMER_BASED_WRAP`` picks them from the model's ``_no_split_modules``); its
``mixed_precision`` is FSDP's (bf16 compute, float32 master shards) and
``fsdp_activation_checkpointing`` recomputes each block in the backward. Everything else (DDP, one
process) goes through the code paths it always did: this module is only consulted when
``is_fsdp(acc)``.

What FSDP changes in the loop, and why:
- The reference model is sharded like the policy (accelerate's ``fsdp2_prepare_model``, frozen, eval
  mode, the same mixed precision), so it costs 1/N of a copy per process, and the KL at step 0 is
  still exactly 0 (both run the same casts).
- Rollouts decode a different number of steps on each process, while a sharded forward is a
  collective (every process all-gathers each block). So the policy is unsharded once for the
  rollout (``gathered``: every block all-gathered, kept so until the rollout ends) and decoding runs
  without any communication; that costs one full copy of the weights in the compute dtype during
  the rollout, as TRL's and verl's colocated generation does.
- ``core.models.sampling`` runs the vision tower by itself when the model accepts its outputs
  (``mm_encoder_outputs``); FSDP's hooks only see parameters used inside a forward of the module
  that holds them, so under FSDP the model is seen through ``RootForward``, whose forward takes the
  pixels (the vision tower runs inside the root's forward, still once per prompt in the
  shared-prefix pass; the same numbers).
- Checkpoints are accelerate's ``save_state`` (torch.distributed.checkpoint shards of the model and
  the optimizer, every process writing its own) beside the loop's own state; the final model is
  gathered to process 0 (``get_state_dict``) and written as one ordinary Hugging Face folder.
- accelerate turns FSDP on only for accelerators (its state sets ``DistributedType.FSDP`` for GPU
  kinds); without a GPU, ``make_accelerator`` selects the same plugin over the gloo processes
  ``accelerate launch`` starts, so the CPU tests run the very code the GPUs do.

Not measured under FSDP: the policy-gradient variance (``grad_var``), whose per-micro-batch
gradients would each need a reduce-scatter.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
from pathlib import Path

import torch
from accelerate import Accelerator
from accelerate.state import AcceleratorState, PartialState
from accelerate.utils import DistributedType, FullyShardedDataParallelPlugin

STATE_DIR = "state"  # accelerate's save_state folder inside a checkpoint


def make_accelerator() -> Accelerator:
    """The accelerator of a run: as before (``cpu=`` when there is no GPU), and with FSDP selected
    on the CPU too when the launcher asked for it (``ACCELERATE_USE_FSDP``)."""
    if os.environ.get("ACCELERATE_USE_DEEPSPEED", "false").lower() == "true":
        raise ValueError(
            "DeepSpeed is not wired into the training loops (configs/accelerate/zero3.yaml is untested): "
            "shard with configs/accelerate/fsdp.yaml"
        )
    die_with_launcher()
    cpu = not torch.cuda.is_available()
    acc = Accelerator(cpu=cpu)
    wants_fsdp = os.environ.get("ACCELERATE_USE_FSDP", "false").lower() == "true"
    if cpu and wants_fsdp and acc.distributed_type == DistributedType.MULTI_CPU:
        plugin = FullyShardedDataParallelPlugin()  # the launcher's FSDP_* settings, as on GPUs
        if plugin.fsdp_version != 2:
            raise ValueError("FSDP here is FSDP2: set fsdp_version: 2 in the accelerate config")
        if acc.mixed_precision != "no":
            plugin.set_mixed_precision(acc.mixed_precision)
        state = AcceleratorState()
        state.fsdp_plugin = plugin
        state.distributed_type = DistributedType.FSDP
        PartialState._shared_state["distributed_type"] = DistributedType.FSDP
    if acc.distributed_type == DistributedType.FSDP and not acc.is_fsdp2:
        raise ValueError("FSDP here is FSDP2: set fsdp_version: 2 in the accelerate config")
    plugin = getattr(acc.state, "fsdp_plugin", None)
    if is_fsdp(acc) and acc.mixed_precision == "bf16":
        from torch.distributed.fsdp import MixedPrecisionPolicy

        # compute in bf16 but reduce-scatter the gradients in float32 (accelerate's policy reduces
        # in bf16, whose 8-bit mantissa rounds away part of each summand before the fp32 shards add it)
        plugin.mixed_precision_policy = MixedPrecisionPolicy(
            param_dtype=torch.bfloat16, reduce_dtype=torch.float32
        )
    return acc


def die_with_launcher() -> None:
    """A worker of ``accelerate launch`` / torchrun runs in a session of its own (torch elastic
    starts it so), so a kill -9 of the launcher would leave it training on, beside the run a
    resume starts: on Linux it asks the kernel to kill it when its parent, the launcher, dies."""
    if not sys.platform.startswith("linux") or "TORCHELASTIC_RUN_ID" not in os.environ:
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() == 1:  # the launcher died before the request was made
        os._exit(1)


def is_fsdp(acc) -> bool:
    return acc.distributed_type == DistributedType.FSDP


class RootForward:
    """A model seen through its root forward only: ``forward(**kwargs)`` takes the pixels itself,
    so ``core.models.sampling`` runs no sub-module (the vision tower) outside it and FSDP's hooks
    gather every parameter where it is used. Attributes are the model's; the forward goes through
    ``call`` (a DDP wrapper, say) when given."""

    def __init__(self, model: torch.nn.Module, call=None, recomputes: bool = False):
        self.__dict__["_model"] = model
        self.__dict__["_call"] = call if call is not None else model
        self.__dict__["recomputes"] = recomputes  # activation checkpointing: see policy_logprobs

    def __getattr__(self, name):
        return getattr(self._model, name)

    def forward(self, **kwargs):
        return self._call(**kwargs)

    __call__ = forward


def view(acc, model):
    """The model as the sampling functions should see it under this accelerator (None stays None)."""
    if not is_fsdp(acc) or model is None:
        return model
    return RootForward(model, recomputes=bool(acc.state.fsdp_plugin.activation_checkpointing))


def policy_logprobs(model, inputs, completions, mask, group_size: int, call=None, temperature: float = 1.0):
    """``prefix_logprobs`` (the prompt run once, its KV cache shared by its group_size answers); under
    activation checkpointing ``completion_logprobs`` (one forward over prompt + answer, no cache):
    a block recomputed in the backward would append its keys and values to the cache again."""
    from core.models.sampling import completion_logprobs, prefix_logprobs

    if isinstance(model, RootForward) and model.recomputes:
        return completion_logprobs(
            call or model, inputs, completions, mask, group_size, temperature=temperature
        )
    return prefix_logprobs(model, inputs, completions, mask, group_size, call, temperature=temperature)


def _fsdp_modules(model) -> list:
    from torch.distributed.fsdp import FSDPModule

    return [m for m in model.modules() if isinstance(m, FSDPModule)]


@contextlib.contextmanager
def gathered(acc, model):
    """Under FSDP: every block of ``model`` all-gathered for the duration (then freed again), so that
    forwards inside need no communication and each process may run as many as it likes (decoding).
    Elsewhere: nothing."""
    if not is_fsdp(acc):
        yield model
        return
    mods = _fsdp_modules(model)
    before = []
    for m in mods:
        group = m._get_fsdp_state()._fsdp_param_group  # None for a module without its own parameters
        before.append(group is not None and group.post_forward_mesh_info is not None)
        m.set_reshard_after_forward(False, recurse=False)
    for m in mods:
        m.unshard()
    try:
        yield RootForward(model)
    finally:
        for m, again in zip(mods, before, strict=True):
            m.reshard()
            m.set_reshard_after_forward(again, recurse=False)


def prepare(acc, model, opt):
    """(the model to call, the optimizer to step): FSDP2 shards both; otherwise the model is wrapped
    (DDP) or returned as it is, and the optimizer is left alone (the path the loops always took)."""
    if is_fsdp(acc):
        return acc.prepare(model, opt)
    return acc.prepare(model), opt


def prepare_frozen(acc, model):
    """A frozen model (the reference) sharded like the policy under FSDP; as it is otherwise."""
    if not is_fsdp(acc):
        return model
    from accelerate.utils.fsdp_utils import fsdp2_prepare_model

    model = fsdp2_prepare_model(acc, model)
    return model.eval().requires_grad_(False)


def save_state(acc, folder: Path) -> None:
    """Every process writes its shards of the model and optimizer (accelerate's ``save_state``)."""
    if acc.is_main_process:
        (folder / STATE_DIR).mkdir(parents=True, exist_ok=True)
    acc.wait_for_everyone()  # each process writes its own RNG file into the folder
    acc.save_state(str(folder / STATE_DIR), safe_serialization=True)
    acc.wait_for_everyone()  # and finishes it before process 0 renames the checkpoint into place


def load_state(acc, folder: Path) -> None:
    if not (folder / STATE_DIR).is_dir():
        raise ValueError(f"{folder} holds no sharded state ({STATE_DIR}/): it was not written under FSDP")
    acc.load_state(str(folder / STATE_DIR))


def save_full_model(acc, model, processor, folder: Path) -> None:
    """One ordinary Hugging Face folder from the shards: gathered to process 0 (every process must
    call this), written to a temporary folder and renamed into place."""
    sd = acc.get_state_dict(model)  # collective: full tensors on process 0, {} elsewhere
    if acc.is_main_process:
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        bare = acc.unwrap_model(model)
        bare.save_pretrained(tmp, state_dict=sd, safe_serialization=True)
        processor.save_pretrained(tmp)
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
    acc.wait_for_everyone()
