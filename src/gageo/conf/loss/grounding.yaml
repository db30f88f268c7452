# @package model
# Loss-ablation row (a), the base: box L1 + GIoU + focal objectness + mask BCE + Dice on the final
# predictions only; no deep supervision (no intermediate heads are built), no contrastive, no pose.
defaults:
  - deep_supervision
  - _self_

criterion:
  use_deep_supervision: false

net:
  supervision_layers: []
