"""The window grid of an area search: which raster windows the model looks at, and each window's transforms.

The model was trained on satellite tiles of a fixed ground resolution (``model_gsd_m`` metres per pixel at
its input side S; SynthCity's default is ``tile_extent_m / raw_size`` = 0.75 m), so a window covers
``window_m = S * model_gsd_m`` metres of ground (the training tile's footprint) and spans ``round(window_m
/ pixel_size)`` raster pixels, read resampled to S x S. Windows step by ``floor(window_px * (1 - overlap))``
pixels (or ``round(stride_m / pixel_size)``, at most a window, when ``search.stride_m`` is set), so
neighbours overlap by at least ``overlap`` of a window; the last window of a row or column is
moved back to end flush with the raster's edge (it then overlaps its neighbour more), so every pixel is
covered and no window reaches outside the raster. A raster smaller than one window is refused.

Each window carries the affine transform from its model-input pixels (S x S, continuous, top-left corner
(0, 0)) to map coordinates: the window's transform (``rasterio.windows.transform``) scaled by window_px / S, which is what every prediction is mapped through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from gageo.search.raster import AreaRaster, RasterError, apply

__all__ = ["SearchWindow", "axis_offsets", "window_grid", "window_side_px", "windows_near"]


@dataclass(frozen=True)
class SearchWindow:
    """One window: its place in the grid, its raster pixels and its model-pixel -> map transform."""

    index: int
    grid_row: int
    grid_col: int
    col_off: int
    row_off: int
    size_px: int             # raster pixels a side (square)
    model_side: int          # the model's input side S the window is read at
    model_transform: Any     # affine.Affine: model-input pixel (x, y) in [0, S] -> map (x, y)

    @property
    def key(self) -> tuple[int, int, int, int]:
        return (self.col_off, self.row_off, self.size_px, self.model_side)

    def map_box(self) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) of the window in map coordinates."""
        left, top = apply(self.model_transform, 0, 0)
        right, bottom = apply(self.model_transform, self.model_side, self.model_side)
        return (min(left, right), min(bottom, top), max(left, right), max(bottom, top))


def window_side_px(area: AreaRaster, model_side: int, model_gsd_m: float, window_m: float | None = None) -> int:
    """Raster pixels a window spans: ``window_m`` (default ``model_side * model_gsd_m``) / pixel size."""
    if model_gsd_m <= 0:
        raise ValueError(f"model_gsd_m must be > 0, got {model_gsd_m}")
    metres = float(window_m) if window_m else model_side * float(model_gsd_m)
    side = int(round(metres / area.pixel_size_m))
    if side < 1:
        raise RasterError(f"area raster {area.path}: a {metres:g} m window is under one pixel of "
                          f"{area.pixel_size_m:g} m")
    if side > area.width or side > area.height:
        raise RasterError(
            f"area raster {area.path} is {area.width} x {area.height} px of {area.pixel_size_m:g} m "
            f"({area.width * area.pixel_size_m:g} x {area.height * area.pixel_size_m:g} m), smaller than one "
            f"search window of {metres:g} m = {side} px (the model's {model_side} px input at "
            f"{metres / model_side:g} m/px); give a larger area or a smaller window_m")
    return side


def axis_offsets(length: int, side: int, overlap: float, step: int | None = None) -> list[int]:
    """Window offsets along one axis of ``length`` pixels: step ``floor(side * (1 - overlap))`` (>= 1), or
    ``step`` pixels when given (1 .. side, so no gap is left), the last one flush with the end."""
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    if side > length:
        raise ValueError(f"window side {side} exceeds the axis length {length}")
    if step is not None and not 1 <= step <= side:
        raise ValueError(f"window step {step} px must be in [1, {side}] (the window side)")
    step = step if step is not None else max(1, int(math.floor(side * (1.0 - overlap) + 1e-9)))
    offsets = list(range(0, length - side + 1, step))
    if offsets[-1] != length - side:
        offsets.append(length - side)
    return offsets


def window_grid(area: AreaRaster, model_side: int, side_px: int, overlap: float,
                step_px: int | None = None) -> list[SearchWindow]:
    """Every window of the grid, row-major (north to south, west to east); ``step_px`` overrides the step
    that ``overlap`` gives (``search.stride_m``)."""
    from affine import Affine
    from rasterio.windows import Window
    from rasterio.windows import transform as window_transform

    rows = axis_offsets(area.height, side_px, overlap, step_px)
    cols = axis_offsets(area.width, side_px, overlap, step_px)
    k = side_px / model_side   # raster pixels per model pixel
    out = []
    for gr, r in enumerate(rows):
        for gc, c in enumerate(cols):
            w = window_transform(Window(c, r, side_px, side_px), area.transform)
            t = Affine(w.a * k, w.b * k, w.c, w.d * k, w.e * k, w.f)  # the window's transform, scaled to S
            out.append(SearchWindow(len(out), gr, gc, c, r, side_px, model_side, t))
    return out


def windows_near(windows: list[SearchWindow], centre_xy: tuple[float, float], radius_m: float) -> list[SearchWindow]:
    """The windows whose ground footprint intersects the disc (map coordinates, metres): the exact circle,
    a window whose nearest point is ``radius_m`` away included (not a polygon approximating it)."""
    from shapely.geometry import Point, box

    if radius_m <= 0:
        raise ValueError(f"prior radius must be > 0 m, got {radius_m}")
    centre = Point(float(centre_xy[0]), float(centre_xy[1]))
    return [w for w in windows if box(*w.map_box()).distance(centre) <= float(radius_m)]
