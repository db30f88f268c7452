# @package _global_
# Loss ablation (paper rows a-d): grounding only, + deep supervision, + contrastive, + camera pose (full).
# Each row (the loss_ablation group) sets the loss terms and the network parts they need.
#   python src/train.py +experiment=ablation_loss -m          (any scale: add scale=paper)
task_name: ablation_loss
tags: [ablation, loss]
hydra:
  sweeper:
    params:
      +loss_ablation: grounding,deep_supervision,contrastive,full
