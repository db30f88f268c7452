"""Hand-computed oracles for the numeric core of area search (issue 32, mutation testing): a mask's footprint
in map coordinates (parts, areas, 8-connectivity, the topology-keeping simplification), the heading of a
rotation at the compass points and at the zero-length bound, footprint IoU including its cheap box test and
the zero-union case, greedy merging with its defaults, windows near a prior at the exact circle, and the
raster side: pixel <-> map transforms, an area's bounds and size, the value range a raster's type and
values give, and the scaling of values (nodata, non-finite, clipping) into 8-bit RGB. Tiny GeoTIFFs are
written with rasterio; no network runs. Fast: these tests run once per mutant."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rasterio")
pytest.importorskip("shapely")

from affine import Affine  # noqa: E402
from shapely.geometry import Polygon, box  # noqa: E402

from gageo.search.geometry import (  # noqa: E402
    Candidate,
    heading_from_rotation_deg,
    mask_footprint,
    merge_candidates,
    polygon_iou,
)

# 0.5 m pixels, top-left corner at (100, 200): column c, row r -> x = 100 + 0.5 c, y = 200 - 0.5 r
T = Affine(0.5, 0.0, 100.0, 0.0, -0.5, 200.0)


# ------------------------------------------------------------------------------------------- footprints
def test_mask_footprint_of_an_empty_mask():
    best, parts, area = mask_footprint(np.zeros((4, 5), bool), T)
    assert best is None and parts == 0 and area == 0.0 and type(parts) is int and type(area) is float


def test_mask_footprint_parts_areas_and_the_largest_in_map_coordinates():
    mask = np.zeros((6, 8), bool)
    mask[0:2, 0:3] = True          # 6 px: x 100..101.5, y 199..200
    mask[4:6, 5:8] = True          # 6 px ...
    mask[3, 7] = True              # ... plus one above it: 7 px, x 102.5..104, y 197..198.5
    mask[5, 0] = True              # a lone pixel, 4-apart from everything
    best, parts, area = mask_footprint(mask, T, simplify_px=0)
    assert parts == 3 and type(parts) is int
    assert area == pytest.approx(14 * 0.25) and type(area) is float
    assert best.geom_type == "Polygon" and best.area == pytest.approx(7 * 0.25)
    assert best.bounds == pytest.approx((102.5, 197.0, 104.0, 198.5))
    expected = box(102.5, 197.0, 104.0, 198.0).union(box(103.5, 198.0, 104.0, 198.5))
    assert best.symmetric_difference(expected).area == pytest.approx(0.0, abs=1e-12)


def test_mask_footprint_joins_diagonal_pixels_into_one_polygon():
    """8-connectivity: pixels touching at a corner are one part; the simplification keeps it one Polygon
    (a plain Douglas-Peucker would split the pinched ring into a MultiPolygon)."""
    mask = np.array([[0, 0, 1], [1, 1, 0], [0, 0, 0]], bool)
    for simplify_px in (0.0, 0.5):
        best, parts, area = mask_footprint(mask, T, simplify_px=simplify_px)
        assert parts == 1 and area == pytest.approx(0.75)
        assert best.geom_type == "Polygon" and best.area == pytest.approx(0.75)
        assert best.bounds == pytest.approx((100.0, 199.0, 101.5, 200.0))


def test_mask_footprint_takes_any_truthy_mask():
    """A {0, 255} PNG mask (or probabilities) is a bool mask: every non-zero pixel is in."""
    mask = np.zeros((4, 4), np.uint8)
    mask[1:3, 1:4] = 255
    best, parts, area = mask_footprint(mask, T)
    assert parts == 1 and area == pytest.approx(1.5) and best.area == pytest.approx(1.5)
    soft = np.where(mask > 0, 0.7, 0.0)
    assert mask_footprint(soft, T)[1:] == (1, pytest.approx(1.5))


def _staircase() -> np.ndarray:
    """A shallow staircase (one row up every 4 columns): its corners are 0.25 .. 0.75 px off the line
    through them, so a half-pixel simplification drops some and a 1.5 px one all of them."""
    mask = np.zeros((8, 20), bool)
    for c in range(20):
        mask[: 1 + c // 4, c] = True
    return mask


def test_mask_footprint_simplifies_by_model_pixels():
    mask = _staircase()
    raw, parts, area = mask_footprint(mask, T, simplify_px=0)
    assert parts == 1 and area == pytest.approx(60 * 0.25) and raw.area == pytest.approx(15.0)
    assert len(raw.exterior.coords) == 13                              # the staircase's 12 corners, closed
    default = mask_footprint(mask, T)[0]                               # 0.5 model px = 0.25 m here
    assert default.equals_exact(raw.simplify(0.25, preserve_topology=True), 0)
    assert len(default.exterior.coords) == 11
    coarse = mask_footprint(mask, T, simplify_px=1.5)[0]               # 0.75 m
    # GEOS's topology-preserving simplifier changed in 3.12: 3 corners (area 12.5) from there on, 4 with
    # the GEOS of shapely 2.0.x; the tolerance reaching it is what is checked, on whichever GEOS is here
    assert coarse.equals_exact(raw.simplify(0.75, preserve_topology=True), 0)
    assert len(coarse.exterior.coords) < len(default.exterior.coords)
    # the tolerance is in pixels of the transform: at 2 m pixels 0.5 px = 1 m
    big = Affine(2.0, 0.0, 0.0, 0.0, -2.0, 0.0)
    assert mask_footprint(mask, big)[0].equals_exact(mask_footprint(mask, big, simplify_px=0)[0].simplify(
        1.0, preserve_topology=True), 0)
    assert mask_footprint(mask, T, simplify_px=-1.0)[0].equals_exact(raw, 0)   # negative: not simplified


# ------------------------------------------------------------------------------------------- heading
def _axis(east: float, south: float) -> np.ndarray:
    r = np.zeros((3, 3))
    r[0, 2], r[1, 2] = east, south
    return r


def test_heading_at_the_compass_points_and_across_north():
    for (east, south), expected in (((0.0, -1.0), 0.0), ((1.0, -1.0), 45.0), ((1.0, 0.0), 90.0),
                                    ((1.0, 1.0), 135.0), ((0.0, 1.0), 180.0), ((-1.0, 1.0), 225.0),
                                    ((-1.0, 0.0), 270.0), ((-1.0, -1.0), 315.0)):
        assert heading_from_rotation_deg(_axis(east, south)) == pytest.approx(expected, abs=1e-12)
    # just west of north wraps to just under 360, never negative; the length does not matter
    west_of_north = heading_from_rotation_deg(_axis(-math.sin(math.radians(1)), -math.cos(math.radians(1))) * 0.5)
    assert west_of_north == pytest.approx(359.0) and type(west_of_north) is float
    assert heading_from_rotation_deg(_axis(0.3, 0.3 * math.sqrt(3)) .tolist()) == pytest.approx(150.0)


def test_heading_of_a_vertical_axis_is_none_below_1e_minus_6():
    assert heading_from_rotation_deg(np.eye(3)) is None
    assert heading_from_rotation_deg(_axis(3e-7, 4e-7)) is None                 # length 5e-7
    assert heading_from_rotation_deg(_axis(1e-6, 0.0)) == pytest.approx(90.0)   # exactly the bound: kept
    assert heading_from_rotation_deg(_axis(0.0, -2e-6)) == pytest.approx(0.0)


# ------------------------------------------------------------------------------------------- IoU and merging
def _stub(bounds, area=1.0):
    """A geometry whose intersection must not be asked for (the cheap tests answer first)."""
    def intersection(_):
        raise AssertionError("intersection computed although the boxes are apart")
    return SimpleNamespace(is_empty=False, bounds=bounds, area=area, intersection=intersection)


def test_polygon_iou_answers_boxes_apart_or_touching_without_intersecting():
    a = _stub((0.0, 0.0, 2.0, 2.0))
    for b in (_stub((2.0, 0.0, 3.0, 2.0)), _stub((-1.0, 0.0, 0.0, 2.0)),     # touching right / left
              _stub((0.0, 2.0, 2.0, 3.0)), _stub((0.0, -1.0, 2.0, 0.0)),     # touching above / below
              _stub((5.0, 5.0, 6.0, 6.0))):
        assert polygon_iou(a, b) == 0.0 and polygon_iou(b, a) == 0.0
    # an empty or missing geometry answers 0 before its bounds are read
    empty = SimpleNamespace(is_empty=True)
    for x, y in ((a, empty), (empty, a), (a, None), (None, a), (empty, empty)):
        assert polygon_iou(x, y) == 0.0


def test_polygon_iou_by_hand():
    a, b = box(0, 0, 2, 2), box(1, 0, 3, 2)
    assert polygon_iou(a, b) == pytest.approx(2 / 6) and type(polygon_iou(a, b)) is float
    small = box(0, 0, 0.5, 0.5)                                   # union 0.25 < 1
    assert polygon_iou(small, small) == 1.0
    assert polygon_iou(small, box(0.25, 0, 0.75, 0.5)) == pytest.approx(0.125 / 0.375)
    # zero-area (but not empty) polygons whose boxes overlap: union 0 -> 0, not a division by zero
    line_a = Polygon([(0, 0), (1, 1), (2, 2)])
    line_b = Polygon([(0, 2), (1, 1), (2, 0)])
    assert not line_a.is_empty and line_a.area == 0.0
    assert polygon_iou(line_a, line_b) == 0.0 and polygon_iou(line_a, line_a) == 0.0


def _cand(score, geom, window):
    return Candidate(score, geom, geom.bounds, (0.0, 0.0), None, window, (0, 0, 1, 1))


def test_merge_candidates_default_threshold_and_top_k():
    a, b, c = box(0, 0, 2, 2), box(1, 0, 3, 2), box(10, 10, 11, 11)  # IoU(a, b) = 1/3 >= 0.3: merged
    cands = [_cand(0.5, a, 0), _cand(0.9, b, 1), _cand(0.7, c, 2)]
    merged = merge_candidates(cands)
    assert [(k.window, k.merged) for k in merged] == [(1, 1), (2, 0)]
    assert [(k.window, k.merged) for k in merge_candidates(cands, nms_iou=0.4)] == [(1, 0), (2, 0), (0, 0)]
    assert [k.window for k in merge_candidates(cands, nms_iou=0.4, top_k=2)] == [1, 2]
    assert [k.window for k in merge_candidates(cands, nms_iou=0.4, top_k=None)] == [1, 2, 0]
    assert merge_candidates([]) == []
    # equal scores: the lower window first
    tie = merge_candidates([_cand(0.6, c, 5), _cand(0.6, box(10, 10, 11, 11.1), 3)])
    assert [(k.window, k.merged) for k in tie] == [(3, 1)]


def test_candidate_centre_is_the_footprint_centroid():
    cand = _cand(0.5, box(2, 4, 6, 12), 0)
    assert cand.centre_xy == (4.0, 8.0) and all(type(v) is float for v in cand.centre_xy)


# ------------------------------------------------------------------------------------------- windows near a prior
def _windows():
    from gageo.search.grid import window_grid
    from gageo.search.raster import AreaRaster

    area = AreaRaster(Path("area.tif"), None, Affine(1.0, 0.0, 0.0, 0.0, -1.0, 100.0), 300, 100, 3, "uint8", 0)
    return window_grid(area, 50, 100, 0.0)        # x 0-100, 100-200, 200-300; y 0-100


def test_windows_near_use_the_exact_circle():
    from gageo.search.grid import windows_near

    windows = _windows()
    # the third window's nearest corner (200, 0) is 30, 40 away: distance exactly 50
    assert [w.index for w in windows_near(windows, (170.0, -40.0), 50.0)] == [1, 2]
    assert [w.index for w in windows_near(windows, (170.0, -40.0), 49.999)] == [1]
    # a corner 0.9999 r away diagonally: a polygon approximating the circle would miss it
    d = 100.0 * 0.9999 / math.sqrt(2)
    assert [w.index for w in windows_near(windows, (300.0 + d, -d), 100.0)] == [2]
    assert [w.index for w in windows_near(windows, (-d, 100.0 + d), 100.0)] == [0]
    assert [w.index for w in windows_near(windows, (150.0, 50.0), 0.5)] == [1]   # a radius under 1 m
    for bad in (0.0, -3.0):
        with pytest.raises(ValueError, match=r"prior radius must be > 0 m, got"):
            windows_near(windows, (0.0, 0.0), bad)


# ------------------------------------------------------------------------------------------- rasters
def _tif(path: Path, bands: np.ndarray, transform: Affine | None = None, crs="EPSG:32632", nodata=None) -> Path:
    """A GeoTIFF of ``bands`` [C,H,W] in their own dtype; 2 m pixels from (400000, 5300000) by default."""
    import rasterio

    transform = Affine(2.0, 0.0, 400_000.0, 0.0, -2.0, 5_300_000.0) if transform is None else transform
    with rasterio.open(path, "w", driver="GTiff", width=bands.shape[2], height=bands.shape[1], count=bands.shape[0],
                       dtype=str(bands.dtype), crs=crs, transform=transform, nodata=nodata) as dst:
        dst.write(bands)
    return path


def _read(area, out_size=None, resampling="nearest", col_off=0, row_off=0, side=None):
    import rasterio

    from gageo.search.raster import read_window

    side = area.width if side is None else side
    with rasterio.open(area.path) as ds:
        return read_window(ds, area, col_off, row_off, side, side, side if out_size is None else out_size,
                           resampling)


def test_pixel_map_transforms_by_hand():
    from gageo.search.raster import apply, map_to_pixel, pixel_to_map

    t = Affine(2.0, 0.5, 1000.0, 0.25, -3.0, 5_000_000.0)          # any affine, rotation terms included
    xs, ys = pixel_to_map(t, [0, 4, 1.5], [0, 2, 10])
    assert xs.tolist() == [1000.0, 1009.0, 1008.0] and ys.tolist() == [5_000_000.0, 4_999_995.0, 4_999_970.375]
    cols, rows = map_to_pixel(t, xs, ys)
    assert cols == pytest.approx([0, 4, 1.5], abs=1e-9) and rows == pytest.approx([0, 2, 10], abs=1e-9)
    assert apply(t, 4, 2) == (1009.0, 4_999_995.0) and all(type(v) is float for v in apply(t, 4, 2))
    # float32 pixel coordinates (model outputs) are computed in float64 (float32 products would be off by
    # ~1e-5 m here, and at UTM northings a float32 sum has 0.5 m steps): each term from the exact float32 value
    t = Affine(0.3, 0.07, 400_000.0, 0.05, -0.3, 5_300_000.0)
    cols32, rows32 = np.float32([1234.567, 17.3]), np.float32([987.654, 3.1])
    x32, y32 = pixel_to_map(t, cols32, rows32)
    assert x32.dtype == np.float64 and y32.dtype == np.float64
    for k in range(2):
        c, r = float(cols32[k]), float(rows32[k])
        assert x32[k] == pytest.approx(0.3 * c + 0.07 * r + 400_000.0, abs=1e-9)
        assert y32[k] == pytest.approx(0.05 * c - 0.3 * r + 5_300_000.0, abs=1e-9)


def test_area_raster_properties_by_hand():
    from rasterio.crs import CRS

    from gageo.search.raster import AreaRaster

    area = AreaRaster(Path("a.tif"), CRS.from_epsg(32632), Affine(0.5, 0.0, 1000.0, 0.0, -0.5, 2000.0), 300, 100, 3,
                      "uint8", 0)
    assert area.pixel_size_m == 0.5 and type(area.pixel_size_m) is float
    assert area.bounds == (1000.0, 1950.0, 1150.0, 2000.0)
    assert area.area_km2 == pytest.approx(300 * 100 * 0.25 / 1e6, rel=1e-12)
    assert area.crs_string == "EPSG:32632"
    custom = CRS.from_proj4("+proj=tmerc +lat_0=0 +lon_0=11.3 +k=0.9996 +x_0=500000 +y_0=0 +ellps=WGS84 +units=m")
    no_epsg = AreaRaster(Path("a.tif"), custom, area.transform, 300, 100, 3, "uint8", 0)
    assert no_epsg.crs_string == custom.to_wkt() and no_epsg.crs_string.startswith("PROJCS")
    assert (area.value_range, area.nodata) == ((0.0, 255.0), None)


def test_open_area_reads_what_search_needs(tmp_path):
    from gageo.search.raster import open_area

    rgb = np.full((3, 6, 8), 7, np.uint8)
    path = _tif(tmp_path / "rgb.tif", rgb)
    area = open_area(path)
    assert (area.path, area.width, area.height, area.count, area.dtype) == (path, 8, 6, 3, "uint8")
    assert type(area.width) is int and type(area.height) is int and type(area.count) is int
    assert area.transform == Affine(2.0, 0.0, 400_000.0, 0.0, -2.0, 5_300_000.0) and area.crs.to_epsg() == 32632
    assert area.mtime_ns == path.stat().st_mtime_ns and area.value_range == (0.0, 255.0) and area.nodata is None
    assert open_area(str(path)).path == path
    # grey (1 band) and RGBA (4) are read too, each with its value range
    grey = open_area(_tif(tmp_path / "grey.tif", np.full((1, 4, 4), 0.5, np.float32)))
    assert (grey.count, grey.dtype, grey.value_range) == (1, "float32", (0.0, 1.0))
    rgba = open_area(_tif(tmp_path / "rgba.tif", np.full((4, 4, 4), 100, np.int16)))
    assert (rgba.count, rgba.value_range) == (4, (0.0, 255.0))
    rgb16 = open_area(_tif(tmp_path / "rgb16.tif", np.full((3, 4, 4), 100, np.uint16), nodata=65535))
    assert (rgb16.value_range, rgb16.nodata) == ((0.0, 255.0), 65535.0) and type(rgb16.nodata) is float
    # a uint8 raster is [0, 255] whatever it holds, even when every pixel is nodata
    assert open_area(_tif(tmp_path / "void.tif", np.zeros((3, 4, 4), np.uint8), nodata=0)).value_range == (0.0, 255.0)


def test_open_area_refuses_what_search_cannot_use(tmp_path):
    from gageo.search.raster import RasterError, open_area

    rgb = np.zeros((3, 4, 4), np.uint8)
    cases = {
        "rot_b": (Affine(0.5, 1.0, 0.0, 0.0, -0.5, 0.0),
                  r"rot_b\.tif: the transform \(0\.5, 1\.0, 0\.0, 0\.0, -0\.5, 0\.0\) is not north-up"),
        "rot_d": (Affine(0.5, 0.0, 0.0, 1.0, -0.5, 0.0), r"rot_d\.tif: the transform .* is not north-up"),
        "west": (Affine(-0.5, 0.0, 0.0, 0.0, -0.5, 0.0), r"is not north-up \(rotation or flipped axes\); warp it"),
        "south_up": (Affine(0.5, 0.0, 0.0, 0.0, 0.5, 0.0), r"south_up\.tif: the transform"),
        "flat": (Affine(0.5, 0.0, 0.0, 0.0, 0.0, 0.0), r"flat\.tif: the transform .* to a north-up grid first"),
        "oblong": (Affine(0.5, 0.0, 0.0, 0.0, -0.6, 0.0), r"oblong\.tif: pixels are not square \(0\.5 x 0\.6 m\)"),
    }
    for name, (transform, message) in cases.items():
        with pytest.raises(RasterError, match=message):
            open_area(_tif(tmp_path / f"{name}.tif", rgb, transform))
    # a zero pixel width (a GeoTIFF cannot store it, a VRT can) is not north-up either
    source = _tif(tmp_path / "source.tif", rgb[:1])
    vrt = tmp_path / "zero_width.vrt"
    vrt.write_text(f"""<VRTDataset rasterXSize="4" rasterYSize="4"><SRS>EPSG:32632</SRS>
  <GeoTransform>0.0, 0.0, 0.0, 0.0, 0.0, -0.5</GeoTransform>
  <VRTRasterBand dataType="Byte" band="1"><SimpleSource><SourceFilename relativeToVRT="0">{source}</SourceFilename>
  <SourceBand>1</SourceBand></SimpleSource></VRTRasterBand></VRTDataset>""")
    with pytest.raises(RasterError, match=r"zero_width\.vrt: the transform \(0\.0, 0\.0, 0\.0, 0\.0, -0\.5, 0\.0\) is "
                                          r"not north-up"):
        open_area(vrt)
    # square up to 1e-9 of the pixel size, the bound included (2**-30 apart at 2**-30 / 1e-9 m pixels)
    a = 0.9313225746154785
    assert abs(a - 0.9313225736841559) == 1e-9 * a
    assert open_area(_tif(tmp_path / "bound.tif", rgb, Affine(a, 0, 0, 0, -0.9313225736841559, 0))).count == 3
    # square up to float noise relative to the pixel size (100 m pixels, 1e-9 m apart)
    coarse = open_area(_tif(tmp_path / "coarse.tif", rgb, Affine(100.0, 0, 0, 0, -(100.0 + 1e-9), 0)))
    assert coarse.pixel_size_m == 100.0
    with pytest.raises(RasterError, match=r"feet\.tif: CRS units are 'US survey foot', not metres; reproject it"):
        open_area(_tif(tmp_path / "feet.tif", rgb, Affine(2.0, 0, 0, 0, -2.0, 0), crs="EPSG:2227"))
    with pytest.raises(RasterError, match=r"lonlat\.tif is in a geographic CRS \(EPSG:4326\); window sizes are in "
                                          r"metres: reproject it to a projected CRS first \(e\.g\. gdalwarp -t_srs "
                                          r"EPSG:326xx for UTM\)"):
        open_area(_tif(tmp_path / "lonlat.tif", rgb, Affine(1e-5, 0, 9.0, 0, -1e-5, 47.0), crs="EPSG:4326"))
    with pytest.raises(RasterError, match=r"none\.tif has no CRS: area search answers in map coordinates; "
                                          r"georeference it \(e\.g\. gdal_edit\.py -a_srs EPSG:xxxx\) or write it "
                                          r"with its CRS"):
        open_area(_tif(tmp_path / "none.tif", rgb, crs=None))
    for count in (2, 5):
        with pytest.raises(RasterError, match=rf"bands{count}\.tif has {count} bands; area search reads RGB \(3\), "
                                              r"RGBA \(4\) or grey \(1\)"):
            open_area(_tif(tmp_path / f"bands{count}.tif", np.zeros((count, 4, 4), np.float32)))
    junk = tmp_path / "junk.tif"
    junk.write_bytes(b"II*\x00 not a tiff")
    with pytest.raises(RasterError, match=r"junk\.tif: rasterio cannot read it \("):
        open_area(junk)
    with pytest.raises(RasterError, match=r"missing\.tif: file not found"):
        open_area(tmp_path / "missing.tif")
    with pytest.raises(RasterError, match="file not found"):
        open_area(tmp_path)                                     # a folder is not a raster file


def _value_range_of(tmp_path, name, bands, nodata=None, given=None):
    from gageo.search.raster import open_area

    return open_area(_tif(tmp_path / f"{name}.tif", bands, nodata=nodata), value_range=given).value_range


def test_value_range_from_the_type_and_a_sample(tmp_path):
    def f32(*values):
        return np.array(values, np.float32).reshape(1, 1, -1).repeat(3, 0)

    assert _value_range_of(tmp_path, "unit", f32(0.0, 0.5, 1.0)) == (0.0, 1.0)          # both bounds inclusive
    assert _value_range_of(tmp_path, "wide", f32(0.0, 1.5)) == (0.0, 255.0)
    assert _value_range_of(tmp_path, "byte", f32(0.0, 255.0)) == (0.0, 255.0)
    assert _value_range_of(tmp_path, "tiny", f32(0.2, 0.7)) == (0.0, 1.0)
    assert _value_range_of(tmp_path, "one", f32(0.7)) == (0.0, 1.0)                       # a single valid pixel
    # integers in [0, 1] are not reflectance: [0, 255]
    assert _value_range_of(tmp_path, "int01", np.array([[[0, 1]]] * 3, np.int16)) == (0.0, 255.0)
    # nodata and NaN are left out of the sample
    assert _value_range_of(tmp_path, "nd", f32(-9999.0, 0.25, 0.5), nodata=-9999.0) == (0.0, 1.0)
    assert _value_range_of(tmp_path, "nan", f32(np.nan, 0.25, 0.5)) == (0.0, 1.0)
    # every band of the sample counts (band 1 alone would say [0, 1])
    bands = np.array([[[0.5, 0.5]], [[0.5, 200.0]], [[0.5, 0.5]]], np.float32)
    assert _value_range_of(tmp_path, "band2", bands) == (0.0, 255.0)
    bands = np.array([[[0.5, 0.5]], [[0.5, 0.5]], [[0.5, 200.0]]], np.float32)
    assert _value_range_of(tmp_path, "band3", bands) == (0.0, 255.0)
    bands = np.array([[[0.5, 200.0]], [[0.5, 0.5]], [[0.5, 0.5]]], np.float32)
    assert _value_range_of(tmp_path, "band1", bands) == (0.0, 255.0)
    grey = np.array([[[0.25, 0.75]]], np.float32)
    assert _value_range_of(tmp_path, "grey", grey) == (0.0, 1.0)


def test_value_range_refusals_and_a_given_range(tmp_path):
    from gageo.search.raster import RasterError

    f32 = np.array([[[0.0, 300.0]]] * 3, np.float32)
    with pytest.raises(RasterError, match=r"over\.tif: float32 values span \[0, 300\], neither \[0, 1\] nor "
                                          r"\[0, 255\], so their brightness scale is unknown; give it as "
                                          r"area_value_range=\[low,high\] \(e\.g\. \[0,4095\] for 12-bit, "
                                          r"\[0,10000\] for reflectance x 10000\), or convert the raster to "
                                          r"8-bit first \(gdal_translate -ot Byte -scale low high 0 255\)$"):
        _value_range_of(tmp_path, "over", f32)
    with pytest.raises(RasterError, match=r"above\.tif: float32 values span \[0, 255\.5\], neither"):
        _value_range_of(tmp_path, "above", np.array([[[0.0, 255.5]]] * 3, np.float32))
    with pytest.raises(RasterError, match=r"neg\.tif: float32 values span \[-0\.5, 0\.5\]"):
        _value_range_of(tmp_path, "neg", np.array([[[-0.5, 0.5]]] * 3, np.float32))
    with pytest.raises(RasterError, match=r"neg255\.tif: float32 values span \[-1, 200\]"):
        _value_range_of(tmp_path, "neg255", np.array([[[-1.0, 200.0]]] * 3, np.float32))
    with pytest.raises(RasterError, match=r"allnd\.tif: no valid pixel in a 2 x 1 sample \(all nodata -9999\.0 "
                                          r"or non-finite\)"):
        _value_range_of(tmp_path, "allnd", np.full((3, 1, 2), -9999.0, np.float32), nodata=-9999.0)
    # a given range wins (as floats), checked
    assert _value_range_of(tmp_path, "given", f32, given=[0, 4095]) == (0.0, 4095.0)
    assert all(type(v) is float for v in _value_range_of(tmp_path, "given2", f32, given=(1, 2)))
    assert _value_range_of(tmp_path, "given8", np.zeros((3, 2, 2), np.uint8), given=[10, 20]) == (10.0, 20.0)
    for bad in ("ab", 5, [1, 2, 3]):
        with pytest.raises(RasterError, match=r"bad\.tif: area_value_range=.*: expected \[low, high\]$"):
            _value_range_of(tmp_path, "bad", f32, given=bad)
    for bad in ([5, 5], [6, 5], [float("nan"), 5], [0, float("inf")], [float("-inf"), 0]):
        with pytest.raises(RasterError, match=r"bad\.tif: area_value_range=.*: expected finite low < high$"):
            _value_range_of(tmp_path, "bad", f32, given=bad)


def _sampled(tmp_path, width: int, height: int) -> np.ndarray:
    """Which pixels of a ``width`` x ``height`` raster a nearest-neighbour sample at most 512 px a side sees
    (``round(side * 512 / longest)`` px, at least 1): read from a probe raster of unique values."""
    import rasterio

    scale = min(1.0, 512 / max(width, height))
    shape = (max(1, round(height * scale)), max(1, round(width * scale)))
    probe = np.arange(width * height, dtype=np.float32).reshape(1, height, width)
    with rasterio.open(_tif(tmp_path / f"probe{width}x{height}.tif", probe)) as ds:
        seen = ds.read(1, out_shape=shape, resampling=rasterio.enums.Resampling.nearest).astype(int)
    mask = np.zeros(width * height, bool)
    mask[seen.ravel()] = True
    return mask.reshape(height, width)


@pytest.mark.parametrize("width, height", [(1024, 4), (2, 1024)])
def test_value_range_samples_at_most_512_px_a_side(tmp_path, width, height):
    """The range comes from a nearest-neighbour sample at most 512 px a side: a raster 1024 px long is looked
    at every other row / column (a 2 px side at 1 of them), so values only in skipped pixels do not count."""
    from gageo.search.raster import open_area

    sampled = _sampled(tmp_path, width, height)
    assert sampled.sum() == 512 * (2 if width == 1024 else 1)
    values = np.full((height, width), 0.5, np.float32)
    values[~sampled] = 200.0                               # out of [0, 1], but never sampled
    bands = np.stack([values] * 3)
    assert open_area(_tif(tmp_path / "hidden.tif", bands)).value_range == (0.0, 1.0)
    bands[1].flat[np.flatnonzero(sampled)[7]] = 200.0     # one sampled pixel of band 2 out of [0, 1]
    assert open_area(_tif(tmp_path / "shown.tif", bands)).value_range == (0.0, 255.0)


def test_value_range_looks_at_every_pixel_under_512_px(tmp_path):
    from gageo.search.raster import open_area

    small = np.full((3, 2, 300), 0.5, np.float32)
    small[2, 1, 299] = 200.0
    assert open_area(_tif(tmp_path / "small.tif", small)).value_range == (0.0, 255.0)


def test_values_to_uint8_by_hand(tmp_path):
    from gageo.search.raster import open_area

    # [0, 1] floats: v * 255 in float64 rounded half to even, clipped; nodata, NaN and inf black. The float32
    # values are not the decimals: 0.3 is 0.30000001 (76.500003 -> 77; in float32 arithmetic 76.5 -> 76),
    # 0.7 is 0.69999999 (178.49999 -> 178), 0.9 is 0.89999998 (229.49999 -> 229)
    values = np.array([[0.0, 0.2, 0.3, 1.0], [0.5, -0.1, 1.2, 0.7], [np.nan, np.inf, -9999.0, 0.1],
                       [0.9, 0.4, 0.6, 0.8]], np.float32)
    area = open_area(_tif(tmp_path / "unit.tif", np.stack([values] * 3), nodata=-9999.0), value_range=[0, 1])
    grey = _read(area)[..., 0]
    expected = [[0, 51, 77, 255], [128, 0, 255, 178], [0, 0, 0, 26], [229, 102, 153, 204]]
    assert grey.dtype == np.uint8 and grey.tolist() == expected
    # a float raster of [0, 255] comes back as uint8, rounded
    area = open_area(_tif(tmp_path / "f255.tif", np.full((3, 2, 2), 100.4, np.float32)))
    assert area.value_range == (0.0, 255.0)
    out = _read(area)
    assert out.dtype == np.uint8 and (out == 100).all() and out.shape == (2, 2, 3)
    # a given range: (v - lo) * 255 / (hi - lo)
    u16 = np.array([[[1000, 1510, 3040, 500]]] * 3, np.uint16).repeat(4, 1)
    area = open_area(_tif(tmp_path / "u16.tif", u16), value_range=[1000, 3040])
    assert _read(area)[0, :, 0].tolist() == [0, 64, 255, 0]
    # uint8 with a given range is scaled too; uint8 [0, 255] as it is; its nodata black
    u8 = np.array([[[10, 15, 20, 200]]] * 3, np.uint8).repeat(4, 1)
    assert _read(open_area(_tif(tmp_path / "u8r.tif", u8), value_range=[10, 20]))[0, :, 0].tolist() == [0, 128, 255, 255]
    assert _read(open_area(_tif(tmp_path / "u8.tif", u8, nodata=15)))[0, :, 0].tolist() == [10, 0, 20, 200]
    # a given range that only looks like [0, 255] is scaled: (v - 1) * 255 / 254, v * 255 / 256
    u8 = np.array([[[1, 129, 255, 0]]] * 3, np.uint8).repeat(4, 1)
    assert _read(open_area(_tif(tmp_path / "u8a.tif", u8), value_range=[1, 255]))[0, :, 0].tolist() == [0, 129, 255, 0]
    assert _read(open_area(_tif(tmp_path / "u8b.tif", u8), value_range=[0, 256]))[0, :, 0].tolist() == [1, 128, 254, 0]
    # grey: the one band in all three channels; RGB: the bands in order (RGBA: alpha dropped)
    one = open_area(_tif(tmp_path / "g.tif", np.array([[[3, 4], [5, 6]]], np.uint8)))
    assert _read(one).tolist() == [[[3, 3, 3], [4, 4, 4]], [[5, 5, 5], [6, 6, 6]]]
    rgba = np.stack([np.full((2, 2), v, np.uint8) for v in (1, 2, 3, 4)])
    assert _read(open_area(_tif(tmp_path / "rgba.tif", rgba))).tolist() == [[[1, 2, 3]] * 2] * 2


def test_read_window_offsets_size_and_resampling(tmp_path):
    from gageo.search.raster import open_area

    cols = np.tile(np.array([0, 200] * 4, np.uint8), (8, 1))    # columns alternate 0 / 200
    cols[:, 4:] += 10
    area = open_area(_tif(tmp_path / "stripes.tif", np.stack([cols, cols + 1, cols + 2])))
    window = _read(area, col_off=4, row_off=2, side=4)
    assert window.shape == (4, 4, 3) and window[0, :, 0].tolist() == [10, 210, 10, 210]
    assert window[0, 0].tolist() == [10, 11, 12]
    # the default resampling is bilinear: halving the stripes blends them, nearest picks one of them
    import rasterio

    from gageo.search.raster import read_window

    with rasterio.open(area.path) as ds:
        default = read_window(ds, area, 0, 0, 8, 8, 4)
        bilinear = read_window(ds, area, 0, 0, 8, 8, 4, "bilinear")
        nearest = read_window(ds, area, 0, 0, 8, 8, 4, "nearest")
    assert np.array_equal(default, bilinear) and not np.array_equal(default, nearest)
    assert set(nearest[..., 0].ravel().tolist()) <= {0, 10, 200, 210}
    assert default.flags["C_CONTIGUOUS"]


def test_read_overview_size_scale_and_resampling(tmp_path):
    from gageo.search.raster import open_area, read_overview

    # small: enlarged to 800 px on its long side, nearest (the pixels stay crisp)
    small = np.array([[[0, 200, 0, 200, 0, 200, 0, 200, 0, 200]] * 5] * 3, np.uint8)
    image, scale = read_overview(open_area(_tif(tmp_path / "small.tif", small)))
    assert image.shape == (400, 800, 3) and scale == 80.0 and set(image[..., 0].ravel().tolist()) == {0, 200}
    # mid-sized (between 800 and 1600 px): as it is
    mid = np.zeros((3, 2, 1000), np.uint8)
    image, scale = read_overview(open_area(_tif(tmp_path / "mid.tif", mid)))
    assert image.shape == (2, 1000, 3) and scale == 1.0
    # large: down to 1600 px by averaging (alternating 0 / 200 columns become 100); a 2 px side stays >= 1 px
    big = np.tile(np.array([0, 200], np.uint8), (3, 2, 1600))
    image, scale = read_overview(open_area(_tif(tmp_path / "big.tif", big)))
    assert image.shape == (1, 1600, 3) and scale == 0.5 and type(scale) is float
    assert np.abs(image[..., 0].astype(int) - 100).max() <= 1
    image, scale = read_overview(open_area(_tif(tmp_path / "big2.tif", big)), max_side=400, min_side=100)
    assert image.shape == (1, 400, 3) and scale == 0.125
    image, _ = read_overview(open_area(_tif(tmp_path / "small2.tif", small)), min_side=20)
    assert image.shape == (10, 20, 3)
    tall = np.ascontiguousarray(np.swapaxes(big, 1, 2))                  # 2 px wide, 3200 tall
    image, scale = read_overview(open_area(_tif(tmp_path / "tall.tif", tall)))
    assert image.shape == (1600, 1, 3) and scale == 0.5
    # enlarged by a factor that is not a whole number (800 / 3): still only the raster's own values (nearest)
    odd = np.array([[[0, 200, 0], [200, 0, 200], [0, 50, 0]]] * 3, np.uint8)
    image, scale = read_overview(open_area(_tif(tmp_path / "odd.tif", odd)))
    assert image.shape == (800, 800, 3) and scale == 800 / 3
    assert set(image[..., 0].ravel().tolist()) == {0, 50, 200}
    # enlarged by less than 2 (600 -> 800 px): nearest too
    stripes = np.tile(np.array([0, 200], np.uint8), (3, 3, 300))
    image, scale = read_overview(open_area(_tif(tmp_path / "stripes.tif", stripes)))
    assert image.shape == (4, 800, 3) and scale == 800 / 600
    assert set(image[..., 0].ravel().tolist()) == {0, 200}


def test_read_overview_bands_and_nodata(tmp_path):
    from gageo.search.raster import open_area, read_overview

    grey = np.array([[[3, 4], [5, 6]]], np.uint8)
    image, _ = read_overview(open_area(_tif(tmp_path / "grey.tif", grey)), min_side=2)
    assert image.tolist() == [[[3, 3, 3], [4, 4, 4]], [[5, 5, 5], [6, 6, 6]]]
    rgba = np.stack([np.full((2, 2), v, np.uint8) for v in (1, 2, 3, 4)])
    image, _ = read_overview(open_area(_tif(tmp_path / "rgba.tif", rgba)), min_side=2)
    assert image.tolist() == [[[1, 2, 3]] * 2] * 2
    rgb = np.stack([grey[0], grey[0] + 10, grey[0] + 20])
    image, _ = read_overview(open_area(_tif(tmp_path / "nodata.tif", rgb, nodata=4)), min_side=2)
    assert image[..., 0].tolist() == [[3, 0], [5, 6]] and image[0, 0].tolist() == [3, 13, 23]


def test_the_geo_extra_is_required_by_name(monkeypatch):
    import gageo.search.raster as raster

    calls = []
    monkeypatch.setattr(raster, "require", lambda extra, feature: calls.append((extra, feature)))
    assert raster._rasterio().__name__ == "rasterio" and calls == [("geo", "area search")]


# ------------------------------------------------------------------------------------------- the window grid
def test_window_side_at_its_bounds_and_the_message_by_hand():
    from gageo.search.grid import window_side_px
    from gageo.search.raster import AreaRaster, RasterError

    def area(width, height, pixel_m):
        return AreaRaster(Path("a.tif"), None, Affine(pixel_m, 0, 0, 0, -pixel_m, 0), width, height, 3, "uint8", 0)

    assert window_side_px(area(4, 4, 0.5), 112, 0.75, window_m=0.5) == 1        # one pixel: still a window
    assert window_side_px(area(4, 4, 0.5), 112, 0.75, window_m=0.74) == 1       # 1.48 px rounds to 1
    assert window_side_px(area(300, 400, 0.5), 100, 1.5) == 300                 # exactly the narrow side
    with pytest.raises(RasterError, match="under one pixel"):
        window_side_px(area(4, 4, 0.5), 112, 0.75, window_m=0.2)                 # 0.4 px rounds to 0
    for width, height in ((400, 300), (300, 400)):                               # too big on one side only
        with pytest.raises(RasterError, match="smaller than one"):
            window_side_px(area(width, height, 0.5), 350, 0.5)                   # 175 m = 350 px
    with pytest.raises(RasterError, match=r"^area raster a\.tif is 400 x 300 px of 0\.5 m \(200 x 150 m\), smaller "
                                          r"than one search window of 388\.5 m = 777 px \(the model's 518 px input "
                                          r"at 0\.75 m/px\); give a larger area or a smaller window_m$"):
        window_side_px(area(400, 300, 0.5), 518, 0.75)


def test_window_transforms_scale_every_term_of_the_rasters_affine():
    """model pixel (x, y) -> raster pixel (col_off + x k, row_off + y k), k = side / S, through the raster's
    whole affine: the rotation / shear terms scale too (a pure function of the transform it is given)."""
    from gageo.search.grid import window_grid
    from gageo.search.raster import AreaRaster, apply

    t = Affine(0.5, 0.1, 1000.0, 0.2, -0.5, 2000.0)
    area = AreaRaster(Path("a.tif"), None, t, 30, 20, 3, "uint8", 0)
    windows = window_grid(area, 8, 16, 0.5)                   # offsets: cols 0, 8, 14; rows 0, 4
    assert [(w.col_off, w.row_off) for w in windows] == [(0, 0), (8, 0), (14, 0), (0, 4), (8, 4), (14, 4)]
    assert [(w.grid_row, w.grid_col) for w in windows] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    for w in windows:
        assert (w.size_px, w.model_side) == (16, 8) and w.key == (w.col_off, w.row_off, 16, 8)
        for x, y in ((0, 0), (8, 0), (0, 8), (8, 8), (2.5, 6)):
            assert apply(w.model_transform, x, y) == pytest.approx(
                apply(t, w.col_off + 2 * x, w.row_off + 2 * y), abs=1e-9)


def test_window_step_overrides_the_overlap_within_one_to_a_side():
    """``search.stride_m``'s step: offsets 0, step, 2 step ... and the flush last one, on both axes; a step of
    a whole window is allowed (no gap), zero or over a window refused naming the bounds."""
    from gageo.search.grid import axis_offsets, window_grid
    from gageo.search.raster import AreaRaster

    assert axis_offsets(30, 16, 0.5) == [0, 8, 14]                       # from the overlap
    assert axis_offsets(30, 16, 0.5, 5) == [0, 5, 10, 14]                # the step wins over the overlap
    assert axis_offsets(30, 16, 0.0, 16) == [0, 14]                      # a whole window: still no gap
    assert axis_offsets(32, 16, 0.9, 16) == [0, 16]                      # flush already: nothing appended
    assert axis_offsets(17, 16, 0.5, 1) == [0, 1]
    for bad in (0, 17, -3):
        with pytest.raises(ValueError, match=rf"^window step {bad} px must be in \[1, 16\] \(the window side\)$"):
            axis_offsets(30, 16, 0.5, bad)
    area = AreaRaster(Path("a.tif"), None, Affine(0.5, 0, 0, 0, -0.5, 0), 30, 20, 3, "uint8", 0)
    windows = window_grid(area, 8, 16, 0.5, 6)                           # cols 0, 6, 12, 14; rows 0, 4
    assert [(w.col_off, w.row_off) for w in windows] == [(c, r) for r in (0, 4) for c in (0, 6, 12, 14)]
