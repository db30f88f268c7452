# @package model.net
# The MoCo contrastive head (official `use_contrastive_loss: true`): key encoder and queue built; the loss
# must list loss_contrastive (the training loop then passes the masks).
settings:
  contrastive: true
  # arithmetic of the key encoder's momentum (EMA) step (docs/moco_ema.md):
  #   official: k = m*k + (1-m)*q in the weights' dtype, as the official head does; with the bf16 weights of
  #             trainer=deepspeed most of k's weights round back to themselves at m = 0.999 (k barely moves)
  #   fp32_master: the same step on a float32 copy of k (in the checkpoint), rounded into the bf16 weights;
  #             bit-identical to official with float32 weights (trainer=ddp, cpu)
  contrastive_key_encoder_ema: official
