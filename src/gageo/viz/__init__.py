"""Visualisation: prediction overlays (``gageo.viz.overlay``), qualitative grids from a batch and the network
outputs (``gageo.viz.grid``) and the Lightning callback that saves / logs them in evaluation runs
(``gageo.viz.callback.QualitativeGridCallback``, imported lazily because it needs Lightning)."""

from gageo.viz.grid import grid_from_batch, grid_rows_from_batch, save_grid
from gageo.viz.overlay import draw_prompt, qualitative_grid, result_panel, save_png

__all__ = ["draw_prompt", "grid_from_batch", "grid_rows_from_batch", "qualitative_grid", "result_panel",
           "save_grid", "save_png"]
