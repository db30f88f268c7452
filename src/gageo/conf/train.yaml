# Primary config of `python src/train.py`: trains GAGeo, validates every epoch, tests on every split.
# The group choices are in common.yaml (shared with eval.yaml); the command line overrides everything.
# `experiment` is deliberately absent: `python src/train.py +experiment=ablation_loss -m` adds it.
defaults:
  - _self_
  - common

task_name: train
tags: []
seed: 42
train: true
# test the best checkpoint (falls back to the last weights with a warning when none was written)
test: true
# resume: path to a checkpoint (typically <run>/checkpoints/last.ckpt); exact continuation.
# With train=false: the checkpoint (or run folder, meaning its best checkpoint) to test.
ckpt_path: null
# rerun an interrupted sweep: the same command + hydra.sweep.dir=<its folder> resume=true skips the
# finished jobs (status.json finished, same overrides), continues the others exactly from their last.ckpt
resume: false
# every checkpoint is read with torch.load(weights_only=True), whatever TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD
# says; set true only for a checkpoint you trust that holds other Python objects (unpickling runs its code)
allow_pickle: false
# exact mid-epoch resume (the data module's resumable training loader: epoch-pinned order, the batches an
# interrupted epoch already trained on skipped, a seed per sample); false: a plain DataLoader
exact_resume: true
# value returned by src/train.py for sweepers (a key of the logged metrics)
optimized_metric: val/loss
# check the configuration before building anything (errors name the offending key)
validate_config: true
# print the resolved config as a rich tree at start-up
print_config: true
