# Fully sharded data parallel on GPUs (large backbones); Lightning's FSDP strategy writes its own
# (sharded) checkpoints, so the atomic CheckpointIO plugin is not used here.
defaults:
  - default

accelerator: gpu
devices: 8
precision: bf16-mixed
strategy:
  _target_: lightning.pytorch.strategies.FSDPStrategy
  sharding_strategy: FULL_SHARD
  state_dict_type: full
plugins: null
