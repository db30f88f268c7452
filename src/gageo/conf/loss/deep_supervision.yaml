# @package model
# Loss-ablation row (b): grounding terms + deep supervision; no contrastive loss (the network does not
# build its MoCo head) and no camera pose.
defaults:
  - contrastive
  - _self_

# The network builds no MoCo head; the criterion's use_contrastive_loss follows model.net.contrastive.
net:
  contrastive: false
