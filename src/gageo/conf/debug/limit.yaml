# @package _global_
# A few batches of each stage and two epochs: exercises checkpointing, resume and tables quickly.
defaults:
  - default

trainer:
  max_epochs: 2
  limit_train_batches: 4
  limit_val_batches: 2
  limit_test_batches: 2
