# @package _global_
# Loss-ablation row (d): row (c) + the camera-pose terms, the paper's full objective.
defaults:
  - override /loss: full
  - override /deep_supervision: "on"
  - override /contrastive_head: "on"
