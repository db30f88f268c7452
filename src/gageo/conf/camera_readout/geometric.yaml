# @package _global_
# Geometric read-out: the camera head also predicts the camera's distance to the target (in tile sides),
# and the network places the camera behind the predicted target box centre, opposite the predicted
# heading (the optical axis' direction on the reference image): position = box centre - distance * heading
# direction. L1 on that position trains the distance, the box centre and the rotation together; the
# soft-argmax of the heatmap stays in the outputs as soft_argmax_position (untrained here).
defaults:
  - soft_argmax_l1
  - _self_

model:
  net:
    settings:
      camera_distance: true
