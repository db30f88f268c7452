# @package _global_
# Loss-ablation row (c): row (b) + the MoCo contrastive loss.
defaults:
  - override /loss: contrastive
  - override /deep_supervision: "on"
  - override /contrastive_head: "on"
