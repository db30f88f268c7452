# @package _global_
# L1 (|dx| + |dy|, normalised units) on the soft-argmax position instead of the focal heatmap loss: the
# read-out itself is supervised, so a broad blob centred on the tile centre is no longer a minimum.
defaults:
  - heatmap_focal
  - _self_

camera_readout:
  position_term: loss_position_l1
model:
  criterion:
    weights:
      loss_position_l1: 1.0
