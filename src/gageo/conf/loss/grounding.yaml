# @package model.criterion
# The grounding terms only (loss-ablation rows a and b): box L1 + GIoU + focal objectness + mask BCE + Dice;
# no camera pose, no contrastive term (build the network with contrastive_head=off).
defaults:
  - full
  - _self_

terms: [loss_bbox, loss_giou, loss_class, loss_mask_bce, loss_mask_dice]
