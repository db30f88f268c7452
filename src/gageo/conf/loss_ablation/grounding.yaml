# @package _global_
# Loss-ablation row (a): the grounding terms on the final predictions only (no deep supervision, no
# contrastive head, no pose terms).
defaults:
  - override /loss: grounding
  - override /deep_supervision: "off"
  - override /contrastive_head: "off"
