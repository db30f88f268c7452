# Primary config of `python src/eval.py ckpt_path=...`: rebuilds the model from the checkpoint's
# embedded config and evaluates each split x setup x prompt type (plus the mean-box baseline).
# Group choices here only matter for what is NOT taken from the checkpoint (data, trainer, logger);
# `use_checkpoint_config: false` builds the model from these groups instead.
defaults:
  - _self_
  - common
  - override callbacks: eval

task_name: eval
tags: []
seed: 42
ckpt_path: ???
use_checkpoint_config: true
# null: as composed (model.test_precision, default 32-true: float32, no autocast, as the official evaluator);
# fp32 | bf16 (bf16 autocast: trainer.precision=bf16-mixed with model.test_precision=trainer)
precision: null
# checkpoints load without unpickling arbitrary objects; set true only for a checkpoint you trust
allow_pickle: false
# data keys taken from the checkpoint's config unless given here (image size must match the model)
inherit_data_from_checkpoint: true
validate_config: true
print_config: false
