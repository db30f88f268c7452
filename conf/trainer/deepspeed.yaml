# DeepSpeed ZeRO stage 2 on GPUs (the official recipe used Accelerate + DeepSpeed ZeRO-2); needs the
# `deepspeed` package. DeepSpeed writes its own checkpoint folders, so no CheckpointIO plugin.
defaults:
  - default

accelerator: gpu
devices: 8
precision: bf16-mixed
strategy: deepspeed_stage_2
plugins: null
