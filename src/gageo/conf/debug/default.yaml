# @package _global_
# Shared by the debug profiles: CPU, no worker processes, its own task name, plain progress bar.
defaults:
  - override /trainer: cpu

task_name: debug
print_config: false
trainer:
  max_epochs: 1
data:
  num_workers: 0
