# @package _global_
# Spatial-softmax cross-entropy: the position logit map as one softmax over its P x P cells, trained on the
# camera's cell (the cell the focal target forces to 1) instead of the focal heatmap loss; the position is
# still read out by the soft-argmax.
defaults:
  - heatmap_focal
  - _self_

camera_readout:
  position_term: loss_heatmap_ce
model:
  criterion:
    weights:
      loss_heatmap_ce: 0.1
