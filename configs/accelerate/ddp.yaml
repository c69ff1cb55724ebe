# Data parallel (DDP) through accelerate: every process holds the whole policy, reference,
# gradients and optimizer state (docs/scale-out.md). Without a GPU: gloo processes on the CPU.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
mixed_precision: 'no'            # train run autocasts to bf16 on CUDA itself (--precision auto)
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false
downcast_bf16: 'no'
