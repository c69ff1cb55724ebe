# FSDP2 through accelerate's FSDP plugin: parameters, gradients and optimizer state sharded over
# the processes (docs/scale-out.md). `accelerate launch --config_file configs/accelerate/fsdp.yaml
# -m train.cli run ...`; override per run with flags, e.g. --num_processes 2 --mixed_precision no.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
mixed_precision: bf16            # FSDP's compute dtype; master shards stay float32
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false                   # without a GPU the processes run gloo on the CPU (train/distributed.py)
downcast_bf16: 'no'
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP   # one unit per decoder / vision block (_no_split_modules)
  fsdp_reshard_after_forward: true                # ZeRO-3: free each block's gathered weights after use
  fsdp_state_dict_type: SHARDED_STATE_DICT        # checkpoints: torch.distributed.checkpoint shards
  fsdp_offload_params: false
  fsdp_cpu_ram_efficient_loading: false
  fsdp_activation_checkpointing: false            # true: recompute each block in the backward
