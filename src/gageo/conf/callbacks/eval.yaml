# Callbacks of an evaluation run (src/eval.py): the qualitative grids (the Trainer's own progress bar
# shows unless trainer.enable_progress_bar=false).
defaults:
  - qualitative_grid
  - _self_
