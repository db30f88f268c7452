# `last.ckpt` for exact resume: rewritten every `every_n_train_steps` optimizer steps (mid-epoch) and at
# every validation end.
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  save_top_k: 0
  save_last: true
  every_n_train_steps: 100
  enable_version_counter: false
  auto_insert_metric_name: false
