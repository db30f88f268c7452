# Callbacks of a training run: best + last checkpoints, rich progress bar and model summary, LR monitor,
# qualitative grids after the test phase, learning curves after each validation.
defaults:
  - model_checkpoint
  - last_checkpoint
  - rich_progress_bar
  - rich_model_summary
  - lr_monitor
  - qualitative_grid
  - learning_curve
  - _self_
