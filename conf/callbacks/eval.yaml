# Callbacks of an evaluation run (src/eval.py): progress bar and the qualitative grids.
defaults:
  - rich_progress_bar
  - qualitative_grid
  - _self_
