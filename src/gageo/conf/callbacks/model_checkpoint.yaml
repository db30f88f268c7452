# Best checkpoint by a validation metric (paper: lowest validation loss with point prompts).
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "best_epoch{epoch:03d}"
  monitor: val/loss
  mode: min
  save_top_k: 1
  save_last: false
  auto_insert_metric_name: false
  verbose: false
