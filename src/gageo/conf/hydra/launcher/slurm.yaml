# @package hydra.launcher
# SLURM through the submitit launcher (optional extra: pip install "gageo[submitit]"):
#   python src/train.py -m hydra/launcher=slurm +experiment=ablation_loss scale=paper
# Each sweep job gets its own processes (never combine -m with in-process DDP).
defaults:
  - submitit_slurm

timeout_min: 1440
# one task per training process, as Lightning's SLURM environment expects: nodes from trainer.num_nodes,
# tasks and GPUs per node from trainer.devices (scale=paper: 8), so the allocation is what the Trainer asks
nodes: ${trainer.num_nodes}
tasks_per_node: ${gageo_device_count:${trainer.devices}}
gpus_per_node: ${gageo_device_count:${trainer.devices}}
cpus_per_task: 12
mem_gb: 64
partition: null
additional_parameters: {}
