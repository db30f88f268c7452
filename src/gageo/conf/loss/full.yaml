# @package model.criterion
# The paper's full objective (loss-ablation row d, default): box L1 + GIoU + focal objectness + mask BCE +
# Dice, camera pose (position heatmap focal loss + rotation 1 - cos) and the MoCo contrastive loss, each with
# its official weight (configs/default.yaml; gageo.losses.GAGeoCriterion). Deep supervision repeats the
# terms at the layers the network supervises (the deep_supervision group) with one weight per layer.
# The other loss options inherit from this file and list fewer terms.
_target_: gageo.losses.GAGeoCriterion
# the camera-position term is the camera_readout group's choice (default loss_heatmap, the official one)
terms: [loss_bbox, loss_giou, loss_class, loss_mask_bce, loss_mask_dice,
        "${oc.select:camera_readout.position_term,loss_heatmap}", loss_rotation, loss_contrastive]
weights:
  loss_bbox: 5.0
  loss_giou: 2.0
  loss_class: 2.0
  loss_mask_bce: 2.0
  loss_mask_dice: 5.0
  loss_heatmap: 0.1
  loss_rotation: 0.1
  loss_contrastive: 0.1
# one weight per supervised layer of the network, in increasing layer order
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
# beta of the smooth-L1 read-out term (camera_readout=soft_argmax_smooth_l1), in normalised position units
position_smooth_l1_beta: 0.05
