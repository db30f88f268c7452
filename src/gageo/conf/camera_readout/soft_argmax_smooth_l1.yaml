# @package _global_
# Smooth L1 (Huber, beta = model.criterion.position_smooth_l1_beta in normalised units) on the soft-argmax
# position instead of the focal heatmap loss: L1 far from the camera, quadratic within beta of it.
defaults:
  - heatmap_focal
  - _self_

camera_readout:
  position_term: loss_position_smooth_l1
model:
  criterion:
    weights:
      loss_position_smooth_l1: 1.0
