# Single-process CPU training in fp32 (bf16 on CPU is slow and not supported everywhere).
defaults:
  - default

accelerator: cpu
devices: 1
precision: 32-true
