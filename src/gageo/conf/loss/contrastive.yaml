# @package model.criterion
# The grounding terms + the MoCo contrastive loss (loss-ablation row c): the full objective without the
# camera-pose terms (heatmap + rotation).
defaults:
  - full
  - _self_

terms: [loss_bbox, loss_giou, loss_class, loss_mask_bce, loss_mask_dice, loss_contrastive]
