"""The area to search: a georeferenced raster opened with rasterio, checked once, and read window by window.

``open_area(path)`` validates what area search relies on and names the file in every error: the file
exists and rasterio can read it, it has a CRS, the CRS is projected with metre units (window sizes and the
search radius are in metres; a geographic raster must be reprojected first, e.g. ``gdalwarp -t_srs
EPSG:326xx``), the transform is north-up without rotation (rows run south, columns east: the model's
satellite tiles are north-up, so a rotated raster would turn every heading), and it has 1 (grey, repeated),
3 or 4 (alpha dropped) bands. ``read_window`` reads one window resampled to the model's input side through
``DatasetReader.read(window=..., out_shape=..., resampling=...)``; the raster is never read whole.

Pixel values become the model's 8-bit RGB through one linear map per raster, ``value_range`` [lo, hi] ->
[0, 255]: ``uint8`` rasters are taken as they are ([0, 255]); for any other type ``open_area`` looks at a
sample of the raster (at most 512 px a side, nodata left out) and takes floats within [0, 1] as [0, 1]
(reflectance-style), and floats or integers within [0, 255] as [0, 255]. Anything else (16-bit imagery
with values up to 4095 or 65535, reflectance x 10000, negative values) has no range a reader can guess
without darkening or saturating the image, so it is refused with the range seen, unless ``value_range``
is given (``area_value_range=[0,4095]`` on the command line). Values outside the range are clipped to it.
Nodata (the raster's nodata value, its mask or alpha band) is never image data: such pixels are read
masked and become black (0), the collar colour of a warped orthophoto, instead of being scaled like
values (a -9999 float or a 65535 fill used to turn into black or white image content by accident).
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
    value_range: tuple[float, float] = (0.0, 255.0)   # raster values mapped linearly to 0..255
    nodata: float | None = None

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


def open_area(path: str | os.PathLike, value_range: Any = None) -> AreaRaster:
    """Open and check an area raster (see the module docstring); ``RasterError`` naming the file.
    ``value_range``: [lo, hi] of the raster values that map to 0..255 (default: by type, see above)."""
    rasterio = _rasterio()
    p = Path(str(path)).expanduser()
    if not p.is_file():
        raise RasterError(f"area raster {p}: file not found")
    try:
        with rasterio.open(p) as ds:
            crs, transform, width, height, count = ds.crs, ds.transform, ds.width, ds.height, ds.count
            dtype, nodata = ds.dtypes[0], ds.nodata
            if count in (1, 3, 4):
                value_range = _value_range(ds, p, dtype, count, value_range)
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
    return AreaRaster(p, crs, transform, int(width), int(height), int(count), str(dtype), p.stat().st_mtime_ns,
                      value_range, None if nodata is None else float(nodata))


def _value_range(ds: Any, p: Path, dtype: str, count: int, given: Any) -> tuple[float, float]:
    """[lo, hi] of the raster values that become 0..255 (module docstring); ``RasterError`` when neither
    the type nor a sample of the values tells it and none is given."""
    if given is not None:
        try:
            lo, hi = (float(v) for v in given)
        except (TypeError, ValueError):
            raise RasterError(f"area raster {p}: area_value_range={given!r}: expected [low, high]") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise RasterError(f"area raster {p}: area_value_range={given!r}: expected finite low < high")
        return lo, hi
    if dtype == "uint8":
        return 0.0, 255.0
    from rasterio.enums import Resampling

    scale = min(1.0, 512 / max(ds.width, ds.height))
    shape = (3, max(1, round(ds.height * scale)), max(1, round(ds.width * scale)))
    sample = ds.read([1, 1, 1] if count == 1 else [1, 2, 3], out_shape=shape, masked=True,
                     resampling=Resampling.nearest)
    values = np.ma.compressed(sample).astype(np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise RasterError(f"area raster {p}: no valid pixel in a {shape[2]} x {shape[1]} sample (all nodata "
                          f"{ds.nodata!r} or non-finite)")
    lo, hi = float(values.min()), float(values.max())
    if lo >= 0 and hi <= 1.0 and np.issubdtype(np.dtype(dtype), np.floating):
        return 0.0, 1.0
    if lo >= 0 and hi <= 255.0:
        return 0.0, 255.0
    raise RasterError(f"area raster {p}: {dtype} values span [{lo:g}, {hi:g}], neither [0, 1] nor [0, 255], so "
                      "their brightness scale is unknown; give it as area_value_range=[low,high] (e.g. [0,4095] "
                      "for 12-bit, [0,10000] for reflectance x 10000), or convert the raster to 8-bit first "
                      "(gdal_translate -ot Byte -scale low high 0 255)")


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


def _to_uint8(data: np.ndarray, area: AreaRaster) -> np.ndarray:
    """Raster values (a masked array: nodata masked) -> uint8 through ``area.value_range``; masked -> 0."""
    mask = np.ma.getmaskarray(data)
    values = np.ma.getdata(data)
    if area.value_range == (0.0, 255.0) and values.dtype == np.uint8:
        out = values.copy()
    else:
        lo, hi = area.value_range
        scaled = (values.astype(np.float64) - lo) * (255.0 / (hi - lo))
        mask = mask | ~np.isfinite(scaled)
        out = np.clip(np.round(np.nan_to_num(scaled)), 0, 255).astype(np.uint8)
    out[mask] = 0
    return out


def _bands(area: AreaRaster) -> list[int]:
    return [1, 1, 1] if area.count == 1 else [1, 2, 3]


def read_window(ds: Any, area: AreaRaster, col_off: int, row_off: int, width: int, height: int, out_size: int,
                resampling: str = "bilinear") -> np.ndarray:
    """uint8 RGB ``[out_size, out_size, 3]`` of one window of an open dataset (``rasterio.open(area.path)``)."""
    from rasterio.enums import Resampling
    from rasterio.windows import Window

    data = ds.read(_bands(area), window=Window(col_off, row_off, width, height), out_shape=(3, out_size, out_size),
                   resampling=Resampling[resampling], masked=True)
    return np.ascontiguousarray(np.moveaxis(_to_uint8(data, area), 0, -1))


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
        data = ds.read(_bands(area), out_shape=(3, h, w), masked=True,
                       resampling=Resampling.average if scale < 1 else Resampling.nearest)
    return np.ascontiguousarray(np.moveaxis(_to_uint8(data, area), 0, -1)), w / area.width
