# @package _global_
# Loss-ablation row (b): row (a) + deep supervision.
defaults:
  - override /loss: grounding
  - override /deep_supervision: "on"
  - override /contrastive_head: "off"
