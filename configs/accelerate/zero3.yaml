# UNTESTED, and refused by `train run` / `train sft` today (one line: use fsdp.yaml).
# DeepSpeed ZeRO-3 through accelerate, kept as the starting point for that path (docs/scale-out.md):
# `deepspeed` (0.20.3) installs from the registry here as a pure-Python wheel (its kernels are
# JIT-compiled on first use and need CUDA), but accelerate runs DeepSpeed only on GPUs, so no test
# on this CPU can exercise it; and the training loops would still have to hand the optimizer to
# DeepSpeed's engine and gather ZeRO-3 partitions around each rollout, as they do under FSDP.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false
deepspeed_config:
  zero_stage: 3
  zero3_init_flag: false
  zero3_save_16bit_model: true
  offload_optimizer_device: none
  offload_param_device: none
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
