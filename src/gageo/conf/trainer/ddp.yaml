# Data-parallel training (a single run; do not combine with -m sweeps). On GPUs NCCL is used; on a
# CPU-only machine `accelerator: auto` falls back to CPU processes with the gloo backend.
# Set `trainer.devices` to the number of processes; `data.batch_size` is per process.
defaults:
  - default

accelerator: auto
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  # a batch uses one prompt type, so the other prompt embeddings (and, per loss config, some heads) get
  # no gradient in that step; DDP must detect them or it stops at the second step
  find_unused_parameters: true
  # official train_ddp.py: each rank keeps its own buffers (the MoCo queue and pointer); the default True
  # would overwrite every rank's queue with rank 0's at each forward
  broadcast_buffers: false
  start_method: popen
sync_batchnorm: false
use_distributed_sampler: true
