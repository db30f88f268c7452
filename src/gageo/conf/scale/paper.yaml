# @package _global_
# Paper scale (datasets_metrics.md §1.6): large GAGeo on CMA-Loc with the official weights from local
# paths, 518 px, per-GPU batch 3 x accumulation 4 x 8 GPUs = 96, 30 epochs with 5 warm-up, bf16,
# AdamW (1e-5 / 5e-4 / 1e-4, wd 1e-4), grad clip 1.0, seed 42, best checkpoint = lowest val loss
# with point prompts, frozen DINOv2 encoder and SAM2.1 prompt encoder at every size. Weight paths must be
# set (e.g. in conf/local/default.yaml), or the run refuses to start, naming each missing key:
#   model.weights.backbone (π³ model.safetensors; carries the encoder) and .sam2 (sam2.1_hiera_large.pt),
#   or model.weights.gageo for the official checkpoint; model.weights.allow_random_encoders=true trains
#   from random weights anyway (rehearsals only; see conf/model/gageo.yaml).
defaults:
  - override /size: large
  - override /data: cmaloc
  - override /trainer: ddp
  # the official recipe trains on tiles that show their target only (no target-free tiles)
  - override /presence: "off"

seed: 42
data:
  image_size: 518
  batch_size: 3
  num_workers: 8
trainer:
  accelerator: gpu
  devices: 8
  precision: bf16-mixed
  max_epochs: 30
  accumulate_grad_batches: 4
  gradient_clip_val: 1.0
model:
  optimizer:
    lr_backbone: 1.0e-5
    lr_new_tokens: 5.0e-4
    lr_heads: 1.0e-4
    weight_decay: 1.0e-4
  scheduler:
    warmup_epochs: 5
  val_prompt: point
  net:
    settings:
      # the paper's recipe (official train.py): the encoder and the SAM2 prompt parts never train
      freeze_encoder: true
callbacks:
  model_checkpoint:
    monitor: val/loss
    mode: min
  last_checkpoint:
    every_n_train_steps: 500
