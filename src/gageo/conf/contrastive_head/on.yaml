# @package model.net
# The MoCo contrastive head (official `use_contrastive_loss: true`): key encoder and queue built; the loss
# must list loss_contrastive (the training loop then passes the masks).
contrastive: true
