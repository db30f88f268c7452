# @package _global_
# Camera-position read-out, one axis (docs/camera_readout.md). heatmap_focal (default; the official
# recipe): the CornerNet focal loss (log1p-damped) on the position logit map, the position read out by the
# soft-argmax of the upsampled map. The other options inherit from this file and change what differs.
camera_readout:
  # the criterion's position term, put in place of the heatmap term in loss/full.yaml's list (the loss
  # options without the camera terms leave it out, whatever the read-out)
  position_term: loss_heatmap
