# @package model
# Loss-ablation row (d), the paper's full objective (default): box L1 + GIoU + focal objectness +
# mask BCE + Dice, deep supervision at ${model.net.supervision_layers} (weights 0.1 / 0.3 / 0.6),
# MoCo contrastive loss, and camera pose (position heatmap focal loss + rotation 1 - cos).
# Weights and settings are the official configs/default.yaml values (gageo.losses.GAGeoCriterion).
# Rows (a)-(c) inherit from this file and only switch parts off.
criterion:
  _target_: gageo.losses.GAGeoCriterion
  weight_bbox: 5.0
  weight_giou: 2.0
  weight_class: 2.0
  weight_mask_bce: 2.0
  weight_mask_dice: 5.0
  weight_heatmap: 0.1
  weight_rotation: 0.1
  weight_contrastive: 0.1
  use_deep_supervision: true
  # follows the network: no MoCo head, no contrastive term (and no masks passed to the network)
  use_contrastive_loss: ${model.net.contrastive}
  use_rot_pos_supervision: true
  use_heatmap_loss: true
  # one weight per supervised layer, in increasing layer order
  supervision_layers: ${model.net.supervision_layers}
  supervision_weights: [0.1, 0.3, 0.6]
  matcher_cost_class: 1.0
  matcher_cost_bbox: 5.0
  matcher_cost_giou: 2.0
  focal_alpha: 0.25
  focal_gamma: 2.0
  heatmap_sigma: 0.05
  heatmap_focal_alpha: 2.0
  heatmap_focal_beta: 4.0
  smooth_rotation: true

net:
  contrastive: true
