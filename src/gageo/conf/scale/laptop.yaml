# @package _global_
# Laptop scale (default): tiny GAGeo on SynthCity on the CPU, sized so that `python src/train.py`
# finishes in minutes on 2 cores and learns. Learning rates are raised from the paper's because the
# tiny network is trained from scratch (no pretrained encoder / backbone).
defaults:
  - override /size: tiny
  - override /data: synthcity
  - override /trainer: cpu

# budget: 12 epochs x 1600 samples (800 per setup) / batch 8 (data/synthcity.yaml) = 2400 optimizer steps
# (17 min on the 2-core machine of 2026-12-16, an estimated 22 min on the slower AMD EPYC of 2026-12-22;
# SynthCity generation and testing included). Pose-loss weights x10 and a wider heatmap target were
# tried on 2026-12-22 and changed nothing in 800 steps (README, Laptop-scale results): not adopted.
data:
  train_samples_per_epoch: {d2s: 800, g2s: 800}
trainer:
  max_epochs: 12
model:
  optimizer:
    lr_backbone: 1.0e-3
    lr_new_tokens: 2.0e-3
    lr_heads: 1.0e-3
  scheduler:
    warmup_epochs: 0.5
