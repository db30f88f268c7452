# `last.ckpt` for exact resume: rewritten every `every_n_train_steps` optimizer steps (mid-epoch, so a
# killed run loses at most that many steps) and once more when training ends. Not at validation ends
# (Lightning saves at epoch / validation ends only when every_n_train_steps is null).
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  save_top_k: 0
  save_last: true
  every_n_train_steps: 100
  enable_version_counter: false
  auto_insert_metric_name: false
