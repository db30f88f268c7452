# Checkpoints and LR monitor without rich output (CI logs, tests, batch jobs).
defaults:
  - model_checkpoint
  - last_checkpoint
  - lr_monitor
  - _self_
