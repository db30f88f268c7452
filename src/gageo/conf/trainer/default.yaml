# Lightning Trainer shared by every trainer option. Gradient clipping by global norm 1.0 (paper);
# checkpoints are written atomically (temp file + os.replace) by the AtomicCheckpointIO plugin.
_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
min_epochs: 1
max_epochs: 30
accelerator: cpu
devices: 1
num_nodes: 1
precision: 32-true
gradient_clip_val: 1.0
gradient_clip_algorithm: norm
accumulate_grad_batches: 1
max_steps: -1
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
val_check_interval: null
fast_dev_run: false
overfit_batches: 0.0
check_val_every_n_epoch: 1
log_every_n_steps: 5
num_sanity_val_steps: 0
deterministic: false
benchmark: false
plugins:
  - _target_: gageo.engine.checkpoint_io.AtomicCheckpointIO
