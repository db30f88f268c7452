# @package _global_
# Loss ablation (paper rows a-d): grounding only, + deep supervision, + contrastive, + camera pose (full).
#   python src/train.py +experiment=ablation_loss -m          (any scale: add scale=paper)
task_name: ablation_loss
tags: [ablation, loss]
hydra:
  sweeper:
    params:
      loss: grounding,deep_supervision,contrastive,full
