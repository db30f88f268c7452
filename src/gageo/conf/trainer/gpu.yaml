# One GPU, bf16 mixed precision (paper).
defaults:
  - default

accelerator: gpu
devices: 1
precision: bf16-mixed
