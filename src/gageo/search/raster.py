"""The area to search: a georeferenced raster opened with rasterio, checked once, and read window by window.

``open_area(path)`` validates what area search relies on and names the file in every error: the file
exists and rasterio can read it, it has a CRS, the CRS is projected with metre units (window sizes and the
search radius are in metres; a geographic raster must be reprojected first, e.g. ``gdalwarp -t_srs
EPSG:326xx``), the transform is north-up without rotation (rows run south, columns east: the model's
satellite tiles are north-up, so a rotated raster would turn every heading), and it has 1 (grey, repeated),
3 or 4 (alpha dropped) bands. ``read_window`` reads one window resampled to the model's input side through
``DatasetReader.read(window=..., out_shape=..., resampling=...)``; the raster is never read whole.
Pixel values: ``uint8`` as they are; other integer types scaled by their maximum; floats taken as [0, 1].
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gageo.extras import require
from gageo.inference.errors import PredictInputError

__all__ = ["AreaRaster", "RasterError", "apply", "map_to_pixel", "open_area", "pixel_to_map", "read_overview", "read_window"]


class RasterError(PredictInputError):
    """The area raster is missing, unreadable, not georeferenced the way area search needs, or too small."""


def _rasterio():
    require("geo", "area search")
    import rasterio  # the optional geo extra (checked above)

    return rasterio


@dataclass(frozen=True)
class AreaRaster:
    """What area search knows of a raster; ``transform`` maps (col, row) pixel corners to map (x, y)."""

    path: Path
    crs: Any                 # rasterio.crs.CRS (projected, metres)
    transform: Any           # affine.Affine, north-up
    width: int
    height: int
    count: int
    dtype: str
    mtime_ns: int            # with the path, the key of the window feature cache

    @property
    def pixel_size_m(self) -> float:
        return float(self.transform.a)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) in map coordinates."""
        left, top = apply(self.transform, 0, 0)
        right, bottom = apply(self.transform, self.width, self.height)
        return (left, bottom, right, top)

    @property
    def area_km2(self) -> float:
        return self.width * self.height * self.pixel_size_m ** 2 / 1e6

    @property
    def crs_string(self) -> str:
        epsg = self.crs.to_epsg()
        return f"EPSG:{epsg}" if epsg else self.crs.to_wkt()


def open_area(path: str | os.PathLike) -> AreaRaster:
    """Open and check an area raster (see the module docstring); ``RasterError`` naming the file."""
    rasterio = _rasterio()
    p = Path(str(path)).expanduser()
    if not p.is_file():
        raise RasterError(f"area raster {p}: file not found")
    try:
        with rasterio.open(p) as ds:
            crs, transform, width, height, count = ds.crs, ds.transform, ds.width, ds.height, ds.count
            dtype = ds.dtypes[0]
    except rasterio.errors.RasterioIOError as err:
        raise RasterError(f"area raster {p}: rasterio cannot read it ({err})") from err
    if crs is None:
        raise RasterError(f"area raster {p} has no CRS: area search answers in map coordinates; georeference it "
                          "(e.g. gdal_edit.py -a_srs EPSG:xxxx) or write it with its CRS")
    if not crs.is_projected:
        raise RasterError(f"area raster {p} is in a geographic CRS ({crs}); window sizes are in metres: reproject it "
                          "to a projected CRS first (e.g. gdalwarp -t_srs EPSG:326xx for UTM)")
    factor = crs.linear_units_factor[1] if crs.linear_units_factor else 1.0
    if abs(factor - 1.0) > 1e-9:
        raise RasterError(f"area raster {p}: CRS units are {crs.linear_units!r}, not metres; reproject it")
    if transform.b != 0 or transform.d != 0 or transform.a <= 0 or transform.e >= 0:
        raise RasterError(f"area raster {p}: the transform {tuple(transform)[:6]} is not north-up (rotation or "
                          "flipped axes); warp it to a north-up grid first")
    if abs(transform.a + transform.e) > 1e-9 * abs(transform.a):
        raise RasterError(f"area raster {p}: pixels are not square ({transform.a} x {-transform.e} m)")
    if count not in (1, 3, 4):
        raise RasterError(f"area raster {p} has {count} bands; area search reads RGB (3), RGBA (4) or grey (1)")
    return AreaRaster(p, crs, transform, int(width), int(height), int(count), str(dtype), p.stat().st_mtime_ns)


def pixel_to_map(transform: Any, cols: Any, rows: Any) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (col, row) coordinates (continuous; the top-left corner of pixel (0, 0) is (0, 0)) -> map."""
    c, r = np.asarray(cols, dtype=np.float64), np.asarray(rows, dtype=np.float64)
    return transform.a * c + transform.b * r + transform.c, transform.d * c + transform.e * r + transform.f


def map_to_pixel(transform: Any, xs: Any, ys: Any) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of ``pixel_to_map``."""
    return pixel_to_map(~transform, xs, ys)


def apply(transform: Any, x: float, y: float) -> tuple[float, float]:
    """One point through an affine transform, as plain floats (the arithmetic of ``pixel_to_map``)."""
    u, v = pixel_to_map(transform, x, y)
    return float(u), float(v)


def _to_uint8(data: np.ndarray, dtype: str) -> np.ndarray:
    if dtype == "uint8":
        return data
    if np.issubdtype(np.dtype(dtype), np.integer):
        return np.clip(np.round(data.astype(np.float64) * 255.0 / np.iinfo(np.dtype(dtype)).max), 0, 255).astype(np.uint8)
    return np.clip(np.round(np.nan_to_num(data.astype(np.float64)) * 255.0), 0, 255).astype(np.uint8)


def _bands(area: AreaRaster) -> list[int]:
    return [1, 1, 1] if area.count == 1 else [1, 2, 3]


def read_window(ds: Any, area: AreaRaster, col_off: int, row_off: int, width: int, height: int, out_size: int,
                resampling: str = "bilinear") -> np.ndarray:
    """uint8 RGB ``[out_size, out_size, 3]`` of one window of an open dataset (``rasterio.open(area.path)``)."""
    from rasterio.enums import Resampling
    from rasterio.windows import Window

    data = ds.read(_bands(area), window=Window(col_off, row_off, width, height), out_shape=(3, out_size, out_size),
                   resampling=Resampling[resampling])
    return np.ascontiguousarray(np.moveaxis(_to_uint8(data, area.dtype), 0, -1))


def read_overview(area: AreaRaster, max_side: int = 1600, min_side: int = 800) -> tuple[np.ndarray, float]:
    """A downsampled uint8 RGB copy of the whole raster (at most ``max_side`` px a side; a small raster is
    enlarged to ``min_side`` so that the drawing stays legible) and its scale (overview pixels per raster
    pixel); rasterio reads it from the overviews when the file has them."""
    from rasterio.enums import Resampling

    rasterio = _rasterio()
    longest = max(area.width, area.height)
    scale = min(max_side / longest, max(1.0, min_side / longest))
    w, h = max(1, int(round(area.width * scale))), max(1, int(round(area.height * scale)))
    with rasterio.open(area.path) as ds:
        data = ds.read(_bands(area), out_shape=(3, h, w),
                       resampling=Resampling.average if scale < 1 else Resampling.nearest)
    return np.ascontiguousarray(np.moveaxis(_to_uint8(data, area.dtype), 0, -1)), w / area.width
