# @package _global_
# Number of object task tokens: 1 / 2 / 4.
#   python src/train.py +experiment=ablation_task_tokens -m
task_name: ablation_task_tokens
tags: [ablation, task_tokens]
hydra:
  sweeper:
    params:
      task_tokens: obj1,obj2,obj4
