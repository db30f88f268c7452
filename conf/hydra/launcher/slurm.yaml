# @package hydra.launcher
# SLURM through the submitit launcher (optional extra: pip install "gageo[submitit]"):
#   python src/train.py -m hydra/launcher=slurm +experiment=ablation_loss scale=paper
# Each sweep job gets its own processes (never combine -m with in-process DDP).
defaults:
  - submitit_slurm

timeout_min: 1440
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 12
mem_gb: 64
partition: null
additional_parameters: {}
