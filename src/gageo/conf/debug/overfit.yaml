# @package _global_
# Overfit a few training batches (the loss must go towards zero); validation on the same batches.
defaults:
  - default

trainer:
  max_epochs: 30
  overfit_batches: 2
  detect_anomaly: false
test: false
