# @package model.net
# No MoCo contrastive head (official `use_contrastive_loss: false`); the loss must not list loss_contrastive.
settings:
  contrastive: false
contrastive_head: null
