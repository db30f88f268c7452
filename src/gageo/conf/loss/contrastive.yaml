# @package model
# Loss-ablation row (c): row (d) without the camera-pose terms (heatmap + rotation), i.e. grounding
# terms + deep supervision + contrastive.
defaults:
  - full
  - _self_

criterion:
  use_rot_pos_supervision: false
