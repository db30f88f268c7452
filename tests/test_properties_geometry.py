"""Properties of the data geometry, the CMA-Loc record defaults and the area-search tiling (hypothesis).

* ``data/transforms.py``: the official box clip / normalisation (inside [0, 1], a box inside the image
  comes back to its pixels, an axis with nothing inside becomes a 1-px box), xywh <-> xyxy <-> cxcywh
  round trips, the rotation matrices against the Euler product written here, the filled-box mask.
* ``data/cmaloc_geometry.py``: the training window contains the target box and the camera whenever it can
  (at any crop / raw size), the normalised box and camera map back to their raw-satellite pixels through
  the window, the pre-cropped path scales by S / W, S / H, and the missing-camera fallbacks.
* ``data/cmaloc_records.py``: the record-format fallbacks (pitch 90 deg ground / 45 deg drone, case-blind
  in the test style, a legacy yaw, missing roll / yaw / camera / task type).
* ``search/grid.py``, ``search/geometry.py``: windows cover the raster exactly at any ground resolution,
  overlap and window size; model-pixel <-> map round trips through each window's transform; a window's
  centre maps to the centre of its raster pixels at any resolution; boxes and headings to the map.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gageo.data.cmaloc_geometry import CMALocGeometry
from gageo.data.cmaloc_records import DEFAULT_PITCH_DEG, CMALocRecord, CMALocRecordParser
from gageo.data.transforms import (
    clip_xywh_to_cxcywh,
    filled_box_mask,
    rotation_from_degrees,
    xywh_to_xyxy,
    xyxy_to_cxcywh_normalised,
)
from helpers.datasets import rle_of

FAST = settings(max_examples=30, deadline=None, derandomize=True, database=None)


# ----------------------------------------------------------------------------------------- transforms
@FAST
@given(x=st.floats(-50, 150), y=st.floats(-50, 150), w=st.floats(0.5, 120), h=st.floats(0.5, 120),
       size=st.sampled_from([56, 112, 518]))
def test_clip_xywh_to_cxcywh_is_inside_and_round_trips(x, y, w, h, size):
    cx, cy, bw, bh = (float(v) for v in clip_xywh_to_cxcywh(np.array([x, y, w, h]), size))
    assert 0 <= cx - bw / 2 + 1e-6 and cx + bw / 2 - 1e-6 <= 1 and 0 <= cy - bh / 2 + 1e-6 and cy + bh / 2 - 1e-6 <= 1
    assert bw > 0 and bh > 0
    # back to pixels: the clipped box [max(x, 0), min(x + w, S)] on each axis, or a 1-px box around the
    # clamped centre where nothing is left inside
    for lo, ext, c, b in ((x, w, cx, bw), (y, h, cy, bh)):
        x1, x2 = min(max(lo, 0.0), size), min(max(lo + ext, 0.0), size)
        if x2 > x1 + 1e-3:
            assert (c - b / 2) * size == pytest.approx(x1, abs=2e-4 * size)
            assert (c + b / 2) * size == pytest.approx(x2, abs=2e-4 * size)
        elif x2 < x1 - 1e-3 or x2 <= x1:
            centre = min(max(lo + 0.5 * ext, 0.0), size - 1)
            assert b * size == pytest.approx(min(size, centre + 0.5) - max(0.0, centre - 0.5), abs=1e-3)


def test_clip_xywh_to_cxcywh_by_hand():
    # inside: (8, 4, 16, 8) at 32 -> cx (8 + 8) / 32, cy (4 + 4) / 32, w 0.5, h 0.25
    assert clip_xywh_to_cxcywh(np.array([8, 4, 16, 8]), 32).tolist() == [0.5, 0.25, 0.5, 0.25]
    # reaching past both edges: x -8..40 -> 0..32; y 24..40 -> 24..32
    assert clip_xywh_to_cxcywh(np.array([-8, 24, 48, 16]), 32).tolist() == [0.5, 0.875, 1.0, 0.25]
    # entirely left of the image: centre -4 clamped to 0 -> the 1-px interval [0, 0.5]
    assert clip_xywh_to_cxcywh(np.array([-10, 8, 4, 8]), 32).tolist() == [0.25 / 32, 0.375, 0.5 / 32, 0.25]
    # entirely right: centre 40 clamped to S - 1 = 31 -> [30.5, 31.5]
    assert clip_xywh_to_cxcywh(np.array([36, 8, 8, 8]), 32).tolist() == [31 / 32, 0.375, 1 / 32, 0.25]


@FAST
@given(x1=st.floats(0, 100, width=32), y1=st.floats(0, 100, width=32), w=st.floats(1, 50, width=32),
       h=st.floats(1, 50, width=32))
def test_xywh_xyxy_cxcywh_round_trips(x1, y1, w, h):
    xyxy = xywh_to_xyxy(np.array([x1, y1, w, h], np.float32))
    assert xyxy.dtype == np.float32
    assert xyxy.tolist() == [x1, y1, float(np.float32(x1) + np.float32(w)), float(np.float32(y1) + np.float32(h))]
    size = 256
    cx, cy, bw, bh = (float(v) for v in xyxy_to_cxcywh_normalised(xyxy, size, clip=False))
    assert (cx - bw / 2) * size == pytest.approx(x1, abs=1e-3) and (cy + bh / 2) * size == pytest.approx(y1 + h, abs=1e-3)
    assert bw * size == pytest.approx(w, abs=1e-3) and bh * size == pytest.approx(h, abs=1e-3)
    clipped = xyxy_to_cxcywh_normalised(xyxy, size, clip=True)
    np.testing.assert_allclose(clipped, [cx, cy, bw, bh], atol=1e-6)  # inside the image: clipping changes nothing


def test_xyxy_to_cxcywh_unclipped_by_hand():
    out = xyxy_to_cxcywh_normalised(np.array([-8, 0, 8, 16]), 32, clip=False)
    assert out.tolist() == [0.0, 0.25, 0.5, 0.5]  # the part outside is kept
    assert xyxy_to_cxcywh_normalised(np.array([-8, 0, 8, 16]), 32).tolist() == [0.125, 0.25, 0.25, 0.5]


def euler(yaw, pitch, roll):
    """Rz(yaw) Ry(pitch) Rx(roll) from degrees, as three plain matrix products."""
    z, y, x = (math.radians(a) for a in (yaw, pitch, roll))
    rz = [[math.cos(z), -math.sin(z), 0], [math.sin(z), math.cos(z), 0], [0, 0, 1]]
    ry = [[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]]
    rx = [[1, 0, 0], [0, math.cos(x), -math.sin(x)], [0, math.sin(x), math.cos(x)]]

    def mul(a, b):
        return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]

    return mul(mul(rz, ry), rx)


@FAST
@given(yaw=st.floats(-360, 360), pitch=st.floats(-90, 90), roll=st.floats(-180, 180))
def test_rotation_from_degrees_is_the_euler_product(yaw, pitch, roll):
    r = rotation_from_degrees(yaw, pitch, roll)
    assert r.dtype == torch.float32
    np.testing.assert_allclose(r.numpy(), euler(yaw, pitch, roll), atol=1e-6)
    np.testing.assert_allclose((r.double() @ r.double().T).numpy(), np.eye(3), atol=1e-6)
    assert float(torch.det(r.double())) == pytest.approx(1.0, abs=1e-6)


def test_rotation_by_hand():
    assert rotation_from_degrees(90, 0, 0).tolist() == pytest.approx(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]), abs=1e-7)
    # pitch 90 (a ground camera's default): x -> -z
    np.testing.assert_allclose(rotation_from_degrees(0, 90, 0).numpy(), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-7)
    np.testing.assert_allclose(rotation_from_degrees(0, 0, 90).numpy(), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-7)


@FAST
@given(x1=st.floats(-5, 20), y1=st.floats(-5, 20), w=st.floats(0, 20), h=st.floats(0, 20))
def test_filled_box_mask_takes_the_pixels_whose_centres_are_inside(x1, y1, w, h):
    width, height = 16, 12
    mask = filled_box_mask(np.array([x1, y1, x1 + w, y1 + h]), width, height)
    assert mask.shape == (height, width) and mask.dtype == np.uint8
    cols = [c for c in range(width) if x1 <= c + 0.5 < x1 + w]
    rows = [r for r in range(height) if y1 <= r + 0.5 < y1 + h]
    expected = np.zeros((height, width), np.uint8)
    for r in rows:
        expected[r, cols] = 1
    np.testing.assert_array_equal(mask, expected)


# ------------------------------------------------------------------------------------- cmaloc geometry
class Geometry(CMALocGeometry):
    def __init__(self, style, crop, image_size, crop_size=None, missing_camera=None, raw_satellite_size=1280):
        self.style, self.crop, self.image_size, self.crop_size = style, crop, image_size, crop_size
        self.missing_camera, self.raw_satellite_size, self.data_root, self.records = (
            missing_camera, raw_satellite_size, Path("."), [])

    def _late_checks(self, rec):
        pass


def record(box, camera, ref_size, yaw=None, pitch=90.0, roll=0.0, legacy=False) -> CMALocRecord:
    return CMALocRecord(
        index=0, city="c", setup="g2s", query_file="q", reference_file="r", query_size=(64, 64),
        reference_size=ref_size, mono_point=np.zeros(2), mono_bbox=np.array([0, 0, 4, 4.0]), mono_segmentation={},
        sate_bbox=np.asarray(box, dtype=np.float64), sate_segmentation={},
        camera_position=None if camera is None else np.asarray(camera, dtype=np.float64),
        yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll, task_type="ground", size_category=None, shape_category=None,
        legacy_yaw=legacy)


@st.composite
def raw_scene(draw):
    raw = draw(st.sampled_from([200, 280, 400]))
    crop = draw(st.sampled_from([64, 112, 150]))
    bw, bh = draw(st.integers(2, crop // 2)), draw(st.integers(2, crop // 2))
    bx, by = draw(st.integers(0, raw - bw)), draw(st.integers(0, raw - bh))
    # a camera within half a crop of the box: a window holding both exists on most draws
    cx = draw(st.integers(max(0, bx - crop // 2), min(raw, bx + crop // 2)))
    cy = draw(st.integers(max(0, by - crop // 2), min(raw, by + crop // 2)))
    seed = draw(st.integers(0, 1000))
    return raw, crop, (bx, by, bw, bh), (cx, cy), seed


@FAST
@given(scene=raw_scene(), style=st.sampled_from(["official_train", "official_test"]),
       image_size=st.sampled_from([56, 112]))
def test_training_window_contains_box_and_camera_and_maps_back(scene, style, image_size):
    raw, crop, box, camera, seed = scene
    geo = Geometry(style, "random", image_size, crop_size=crop)
    rec = record(box, camera, (raw, raw))
    gen = torch.Generator().manual_seed(seed)
    x0, y0 = geo.crop_window(rec, gen)
    assert 0 <= x0 <= raw - crop and 0 <= y0 <= raw - crop
    lo_x, hi_x = min(box[0], camera[0]), max(box[0] + box[2], camera[0])
    lo_y, hi_y = min(box[1], camera[1]), max(box[1] + box[3], camera[1])
    fits_x, fits_y = hi_x - lo_x <= crop, hi_y - lo_y <= crop
    if fits_x:
        assert x0 <= lo_x and hi_x <= x0 + crop
    if fits_y:
        assert y0 <= lo_y and hi_y <= y0 + crop
    # the same generator state gives the same window; the sample's box and camera map back through it
    target, position, offset = geo._reference_geometry(rec, torch.Generator().manual_seed(seed))
    assert offset == (x0, y0)
    scale = crop / image_size
    cx, cy, w, h = (float(v) for v in target)
    if fits_x and fits_y:
        assert ((cx - w / 2) * image_size * scale + x0) == pytest.approx(box[0], abs=1e-3)
        assert ((cy + h / 2) * image_size * scale + y0) == pytest.approx(box[1] + box[3], abs=1e-3)
        assert w * image_size * scale == pytest.approx(box[2], abs=1e-3)
        assert position[0] * crop + x0 == pytest.approx(camera[0], abs=1e-3)
        assert position[1] * crop + y0 == pytest.approx(camera[1], abs=1e-3)
    assert 0 <= cx - w / 2 + 1e-6 and cx + w / 2 <= 1 + 1e-6


def test_training_window_fallback_centres_the_union():
    """Box at x 10..20, camera at x 190: no 100-px window holds both (raw 300): the window is centred on
    their union (10..190 -> centre 100 -> offset 50), on y the box and camera fit."""
    for style in ("official_train", "official_test"):
        geo = Geometry(style, "random", 100, crop_size=100)
        x0, y0 = geo.crop_window(record((10, 40, 10, 10), (190, 45), (300, 300)), torch.Generator().manual_seed(0))
        assert x0 == 50 and 0 <= y0 <= 40
    # the camera off the image to the right: the training style keeps it (fallback, clamped to W - crop),
    # the test style clips it to the image first
    train = Geometry("official_train", "random", 100, crop_size=100)
    assert train.crop_window(record((250, 10, 20, 20), (1000, 20), (300, 300)), None)[0] == 200


@FAST
@given(width=st.sampled_from([100, 150, 316]), height=st.sampled_from([100, 128, 300]),
       frac=st.tuples(st.floats(0, 0.8), st.floats(0, 0.8), st.floats(0.05, 0.2), st.floats(0.05, 0.2)),
       cam=st.tuples(st.floats(-0.5, 1.5), st.floats(-0.5, 1.5)), style=st.sampled_from(["official_train", "official_test"]))
def test_pre_cropped_reference_scales_by_s_over_w(width, height, frac, cam, style):
    size = 64
    box = (frac[0] * width, frac[1] * height, frac[2] * width, frac[3] * height)
    camera = (cam[0] * width, cam[1] * height)
    geo = Geometry(style, "none", size)
    target, position, offset = geo._reference_geometry(record(box, camera, (width, height)), None)
    assert offset is None
    cx, cy, w, h = (float(v) for v in target)
    assert (cx - w / 2) * width == pytest.approx(box[0], abs=1e-3 * width)
    assert h * height == pytest.approx(box[3], abs=1e-3 * height)
    expected = np.array(cam, np.float64)
    if style == "official_test":
        expected = np.clip(expected, 0, 1)  # the test loader clips the camera; the training one does not
    np.testing.assert_allclose(position, expected, atol=1e-4)


def test_missing_camera_fallbacks():
    rec = record((10, 10, 20, 20), None, (280, 280))
    centre = Geometry("official_train", "none", 56, missing_camera="default_centre", raw_satellite_size=280)
    _, position, _ = centre._reference_geometry(rec, None)
    np.testing.assert_allclose(position, [0.5, 0.5], atol=1e-7)  # 140 px of 280, scaled 56 / 280, / 56
    other_raw = Geometry("official_train", "none", 56, missing_camera="default_centre", raw_satellite_size=560)
    np.testing.assert_allclose(other_raw._reference_geometry(rec, None)[1], [1.0, 1.0], atol=1e-7)
    unsupervised = Geometry("official_train", "none", 56, missing_camera="unsupervised")
    assert unsupervised._reference_geometry(rec, None)[1].tolist() == [0.0, 0.0]
    assert unsupervised._camera_px(rec) is None and centre._camera_px(rec).tolist() == [140.0, 140.0]


def test_rotation_per_style():
    test_style = Geometry("official_test", "none", 56)
    assert torch.equal(test_style._rotation(record((0, 0, 1, 1), None, (8, 8), yaw=None)), torch.eye(3))
    legacy = test_style._rotation(record((0, 0, 1, 1), None, (8, 8), yaw=90.0, pitch=0.0, legacy=True))
    np.testing.assert_allclose(legacy.numpy(), euler(90, 0, 0), atol=1e-6)
    train = Geometry("official_train", "none", 56)
    np.testing.assert_allclose(train._rotation(record((0, 0, 1, 1), None, (8, 8), yaw=None, pitch=45.0)).numpy(),
                               euler(0, 45, 0), atol=1e-6)
    np.testing.assert_allclose(test_style._rotation(record((0, 0, 1, 1), None, (8, 8), yaw=30.0, pitch=60.0, roll=5.0)).numpy(),
                               euler(30, 60, 5), atol=1e-6)


def draws(seed, *ranges):
    """The offsets a window takes from ``torch.Generator().manual_seed(seed)``: one uniform integer draw
    ``torch.randint(lo, hi + 1)`` per axis whose range is not empty, x first (an axis that needs the
    fallback takes no draw)."""
    generator = torch.Generator().manual_seed(seed)
    return [int(torch.randint(lo, hi + 1, (1,), generator=generator)) for lo, hi in ranges]


def window(style, box, camera, seed, raw=300, crop=100, **kwargs):
    geo = Geometry(style, "random", 100, crop_size=crop, **kwargs)
    return list(geo.crop_window(record(box, camera, (raw, raw)), torch.Generator().manual_seed(seed)))


SEEDS = range(6)


def test_training_window_ranges_by_hand():
    """Raw 300 x 300, crop 100: the integer offset range per axis is [max(0, ceil(hi) - 100),
    min(200, floor(lo))] over the union of box and camera; the draw is uniform over it."""
    for seed in SEEDS:
        # camera x 100.000001: 101 - 100 = 1 for the test style (float64 camera); the training style reads
        # the camera in float32 (100.0): 0. y: box 20..30 and camera 5: [0, 5]
        assert window("official_test", (20, 20, 10, 10), (100.000001, 5.0), seed) == draws(seed, (1, 20), (0, 5))
        assert window("official_train", (20, 20, 10, 10), (100.000001, 5.0), seed) == draws(seed, (0, 20), (0, 5))
        # the test style clips the camera (-5, -5) to the image: both axes [0, 0]
        assert window("official_test", (10, 10, 10, 10), (-5.0, -5.0), seed) == [0, 0]
        # a box filling a window on both axes: the window is the box, in either style
        for style in ("official_train", "official_test"):
            assert window(style, (0, 0, 100, 100), (50, 50), seed) == [0, 0]
            assert window(style, (100, 100, 100, 100), None, seed) == [100, 100]
        # no camera: x has the single offset 0 (still one draw), y is [0, 20]
        assert window("official_test", (0, 20, 10, 10), None, seed) == draws(seed, (0, 0), (0, 20))


def test_training_window_fallbacks_by_hand():
    """Where no window holds box and camera on an axis: the window centred on their union, truncated
    in float32 (training style) or rounded (test style), clamped to [0, W - crop]."""
    for seed in SEEDS:
        # box x 10..20, camera x 191.2: centre - 50 = 50.6 (float32 50.599998): 50 truncated, 51 rounded;
        # y (box 40..50, camera 45) takes the only draw, [0, 40]
        assert window("official_train", (10, 40, 10, 10), (191.2, 45.0), seed) == [50, *draws(seed, (0, 40))]
        assert window("official_test", (10, 40, 10, 10), (191.2, 45.0), seed) == [51, *draws(seed, (0, 40))]
        # box x 9.99999999 is 10.0 in float32: (10 + 190) / 2 - 50 = 50 exactly (49.999999995 in float64)
        assert window("official_train", (9.99999999, 40, 10, 10), (190.0, 45.0), seed) == [50, *draws(seed, (0, 40))]
        # a box from x -20 to 30: the training style keeps -20, needs the fallback (-45, clamped to 0) and
        # takes no x draw; the test style clips it to 0..30, whose single offset 0 takes a draw
        assert window("official_train", (-20, 40, 50, 10), None, seed) == [0, *draws(seed, (0, 40))]
        assert window("official_test", (-20, 40, 50, 10), None, seed) == draws(seed, (0, 0), (0, 40))
        # box x 0..100.9: no offset fits (1 > 0); the centre 0.45 rounds to 0
        assert window("official_test", (0, 0, 100.9, 10), None, seed) == [0, 0]
        # no camera in the record, default_centre: the raw centre (150, 150) joins the box 20..30; the union
        # 20..150 is wider than the crop: centred at 85 - 50 = 35 on both axes, in either style
        for style in ("official_train", "official_test"):
            assert window(style, (20, 20, 10, 10), None, seed, missing_camera="default_centre",
                          raw_satellite_size=300) == [35, 35]


def test_training_window_box_is_read_in_float32():
    """Box x 1000.00003 is 1000.0 in float32: inside the window it starts at 1000 - x0 exactly (the
    float64 value would leave 3e-5), so cx = (1000 - x0 + 25) / 100."""
    geo = Geometry("official_train", "random", 100, crop_size=100)
    rec = record((1000.00003, 40.0, 50, 10), None, (2000, 2000))
    for seed in SEEDS:
        x0, y0 = geo.crop_window(rec, torch.Generator().manual_seed(seed))
        target, _, offset = geo._reference_geometry(rec, torch.Generator().manual_seed(seed))
        assert offset == (x0, y0) and 951 <= x0 <= 1000
        assert target.tolist() == [_f32((1025 - x0) / 100), _f32((45 - y0) / 100), _f32(0.5), _f32(0.1)]


def test_camera_position_precision_dtype_and_clip_by_hand():
    """The camera is read in float32 and every step stays float32 (the official loaders' numpy
    arithmetic): position = f32(f32(c * f32(S / W)) / S) for a pre-cropped reference, and
    f32(f32((c - x0) * f32(S / crop)) / S) in a training window (values where the float64 steps would
    round differently). Only the test style clips the position to [0, 1]."""
    rec = record((10, 10, 20, 20), (2.2, 1.3), (333, 517))
    geo = Geometry("official_train", "none", 112)
    assert geo._camera_px(rec).dtype == np.float32
    position = geo._reference_geometry(rec, None)[1]
    expected = [_f32(_f32(_f32(2.2) * _f32(112 / 333)) / 112), _f32(_f32(_f32(1.3) * _f32(112 / 517)) / 112)]
    assert position.dtype == np.float32 and position.tolist() == expected
    assert expected != [_f32(_f32(2.2) * (112 / 333) / 112), _f32(_f32(1.3) * (112 / 517) / 112)]
    # a training window of 150 px at S = 100, pinned to (100, 100) by a box that fills it
    crop = Geometry("official_train", "random", 100, crop_size=150)
    rec = record((100, 100, 150, 150), (101.3, 103.0), (400, 400))
    target, position, offset = crop._reference_geometry(rec, torch.Generator().manual_seed(0))
    scale = _f32(100 / 150)
    expected = [_f32(_f32((_f32(101.3) - 100) * scale) / 100), _f32(_f32((_f32(103.0) - 100) * scale) / 100)]
    assert offset == (100, 100) and position.dtype == np.float32 and position.tolist() == expected
    assert expected != [_f32((_f32(101.3) - 100) * scale / 100), _f32((_f32(103.0) - 100) * scale / 100)]
    assert target.tolist() == [0.5, 0.5, 1.0, 1.0]
    # pre-cropped 200 x 100 at S = 100, camera (250, 50): (125, 50) px, position (1.25, 0.5); the test style
    # clips it to (1, 0.5)
    rec = record((10, 10, 20, 20), (250.0, 50.0), (200, 100))
    for style, expected in (("official_train", [1.25, 0.5]), ("official_test", [1.0, 0.5])):
        position = Geometry(style, "none", 100)._reference_geometry(rec, None)[1]
        assert position.dtype == np.float32 and position.tolist() == expected
    centre = Geometry("official_test", "none", 56, missing_camera="default_centre", raw_satellite_size=280)
    assert centre._camera_px(record((10, 10, 20, 20), None, (280, 280))).dtype == np.float32
    unknown = Geometry("official_test", "none", 56, missing_camera="unsupervised")
    assert unknown._reference_geometry(record((10, 10, 20, 20), None, (280, 280)), None)[1].dtype == np.float32


def test_identity_rotation_is_float32_under_any_default_dtype():
    """A record without yaw gets the float32 identity, like every other rotation (which numpy builds in
    float32), also when torch's default dtype is float64, so a batch never mixes dtypes."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        eye = Geometry("official_test", "none", 56)._rotation(record((0, 0, 1, 1), None, (8, 8), yaw=None))
        turned = Geometry("official_test", "none", 56)._rotation(record((0, 0, 1, 1), None, (8, 8), yaw=30.0))
    finally:
        torch.set_default_dtype(previous)
    assert eye.dtype == torch.float32 and turned.dtype == torch.float32
    assert eye.tolist() == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (plain Python)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def test_query_prompt_scaling_precision_per_style():
    """A 333 x 517 query at S = 112 (sx = 112/333, sy = 112/517, alternating x / y): the training style
    multiplies the float32 values by the float64 factors and rounds once (the official
    ``_resize_mono``); the test style multiplies in float32 by the float32 factors (``EvalDataset``:
    float32 scalar times Python float). Values chosen where the two differ: x 44.4, y 37.3 and y 44.4
    (x 101.7 rounds the same both ways)."""
    values = np.array([44.4, 37.3, 101.7, 44.4])
    sx, sy = 112 / 333, 112 / 517
    factors = [sx, sy, sx, sy]
    train = Geometry("official_train", "none", 112)._scale(values, sx, sy)
    test = Geometry("official_test", "none", 112)._scale(values, sx, sy)
    # float32 x float32 is exact in float64, so rounding it once is numpy's float32 product
    expected_train = [_f32(_f32(v) * f) for v, f in zip(values, factors)]
    expected_test = [_f32(_f32(v) * _f32(f)) for v, f in zip(values, factors)]
    assert train.dtype == np.float32 and test.dtype == np.float32 and train.shape == test.shape == (4,)
    assert train.tolist() == expected_train and test.tolist() == expected_test
    assert [a != b for a, b in zip(expected_train, expected_test)] == [True, True, False, True]
    point = Geometry("official_test", "none", 112)._scale(np.array([333.0, 517.0]), sx, sy)
    assert point.tolist() == [112.0, 112.0]  # the far corner maps to S on both axes


def test_image_sizes_are_read_from_the_header_once(tmp_path):
    """A record without sizes reads (width, height) from the image files under data_root and keeps them;
    a record with sizes never opens a file (here none exists)."""
    from dataclasses import replace

    from PIL import Image

    Image.new("RGB", (7, 5)).save(tmp_path / "q.png")
    Image.new("RGB", (9, 11)).save(tmp_path / "r.png")
    geo = Geometry("official_test", "none", 56)
    geo.data_root = tmp_path
    rec = replace(record((0, 0, 1, 1), None, None), query_file="q.png", reference_file="r.png", query_size=None)
    assert geo.query_size(rec) == (7, 5) and rec.query_size == (7, 5)
    assert geo.reference_size(rec) == (9, 11) and rec.reference_size == (9, 11)
    (tmp_path / "q.png").unlink()
    (tmp_path / "r.png").unlink()
    assert geo.query_size(rec) == (7, 5) and geo.reference_size(rec) == (9, 11)
    given_sizes = replace(record((0, 0, 1, 1), None, (30, 40)), query_file="gone.png", reference_file="gone.png")
    assert geo.query_size(given_sizes) == (64, 64) and geo.reference_size(given_sizes) == (30, 40)


class CheckedGeometry(Geometry):
    """Records which records went through the dataset's late checks."""

    def _late_checks(self, rec):
        self.checked.append(rec.index)


def test_target_box_of_a_sample_by_hand():
    """``target_box(index)`` is the normalised cxcywh box of record ``index`` after its late checks.
    Pre-cropped 200 x 100 reference at S = 100: box (20, 10, 50, 40) px scales by (0.5, 1) to
    (10, 10, 25, 40), centre (22.5, 30): (0.225, 0.3, 0.25, 0.4) in float32. A training window: raw 300,
    crop 100 = S, box (100, 100, 20, 20) with the camera inside it: the box at (100 - x0, 100 - y0) in the
    window of the given generator."""
    from dataclasses import replace

    geo = CheckedGeometry("official_test", "none", 100)
    geo.checked = []
    geo.records = [record((0, 0, 5, 5), None, (200, 100)),
                   replace(record((20, 10, 50, 40), None, (200, 100)), index=1)]
    box = geo.target_box(1)
    assert box.dtype == torch.float32 and geo.checked == [1]
    assert box.tolist() == [_f32(0.225), _f32(0.3), _f32(0.25), _f32(0.4)]
    train = CheckedGeometry("official_train", "random", 100, crop_size=100)
    train.checked = []
    train.records = [record((0, 0, 5, 5), None, (300, 300)),
                     replace(record((100, 100, 20, 20), (110, 110), (300, 300)), index=1)]
    boxes = set()
    for seed in range(4):
        x0, y0 = train.crop_window(train.records[1], torch.Generator().manual_seed(seed))
        got = train.target_box(1, torch.Generator().manual_seed(seed))
        assert got.tolist() == [_f32((110 - x0) / 100), _f32((110 - y0) / 100), _f32(0.2), _f32(0.2)]
        boxes.add(tuple(got.tolist()))
    assert len(boxes) > 1 and train.checked == [1, 1, 1, 1]


# --------------------------------------------------------------------------------- CMA-Loc record fallbacks
class Parser(CMALocRecordParser):
    def __init__(self, style):
        self.style, self.json_file, self.data_root = style, Path("split.json"), Path(".")
        self.reference_folder, self.crop, self.crop_size, self.box_tolerance = "crop_sate", "none", None, 0.1
        self.image_cache = SimpleNamespace(mode="none")


def raw_record(mono="ground_001.jpg", **fields) -> dict:
    rle = rle_of(np.ones((8, 8), np.uint8))
    rec = {"city": "Alpha", "mono_filename": mono, "sat_filename": "s.png", "mono_point": [2.0, 2.0],
           "mono_bbox": [1.0, 1.0, 4.0, 4.0], "mono_segmentation": rle, "sate_bbox": [1.0, 1.0, 4.0, 4.0],
           "sate_segmentation": rle}
    rec.update(fields)
    return {k: v for k, v in rec.items() if v is not _ABSENT}


_ABSENT = object()


@pytest.mark.parametrize(("style", "mono", "pitch"), [
    ("official_train", "ground_001.jpg", 90.0),
    ("official_train", "drone_001.jpg", 45.0),
    ("official_train", "Drone_001.jpg", 90.0),   # CrossViewDataset tests 'drone' case-sensitively
    ("official_test", "Drone_001.jpg", 45.0),    # the eval loader case-blind
    ("official_test", "ground_001.jpg", 90.0),
])
def test_missing_pitch_defaults_by_setup(style, mono, pitch):
    rec, problems = Parser(style)._parse(0, raw_record(mono, relative_yaw=10.0))
    assert not problems
    assert rec.pitch_deg == pitch and rec.roll_deg == 0.0 and rec.yaw_deg == 10.0
    assert DEFAULT_PITCH_DEG == {"g2s": 90.0, "d2s": 45.0}
    assert rec.setup == ("d2s" if "drone" in mono else "g2s")
    assert rec.task_type == ("drone" if rec.setup == "d2s" else "ground")


@FAST
@given(pitch=st.floats(-89, 89), roll=st.floats(-30, 30), style=st.sampled_from(["official_train", "official_test"]),
       drone=st.booleans())
def test_given_angles_are_kept(pitch, roll, style, drone):
    rec, problems = Parser(style)._parse(
        0, raw_record("drone_7.jpg" if drone else "street_7.jpg", relative_yaw=5.0, relative_pitch=pitch, relative_roll=roll))
    assert not problems and (rec.yaw_deg, rec.pitch_deg, rec.roll_deg) == (5.0, pitch, roll)


def test_record_format_fallbacks():
    train, test = Parser("official_train"), Parser("official_test")
    # no yaw at all: the test style takes the identity (pitch = roll = 0), the training style the default pitch
    rec, _ = test._parse(0, raw_record(relative_pitch=30.0))
    assert rec.yaw_deg is None and (rec.pitch_deg, rec.roll_deg) == (0.0, 0.0)
    rec, _ = train._parse(0, raw_record("drone_1.jpg"))
    assert rec.yaw_deg is None and rec.pitch_deg == 45.0
    # legacy yaw ('rotation') only without relative_yaw; null is absent
    rec, _ = test._parse(0, raw_record(rotation=33.0, relative_pitch=20.0))
    assert rec.legacy_yaw and rec.yaw_deg == 33.0 and rec.pitch_deg == 0.0
    rec, _ = train._parse(0, raw_record(rotation=33.0, relative_yaw=12.0))
    assert not rec.legacy_yaw and rec.yaw_deg == 12.0 and rec.pitch_deg == 90.0
    rec, _ = train._parse(0, raw_record(rotation=None))
    assert not rec.legacy_yaw and rec.yaw_deg is None
    # camera null = absent; a given camera is kept; task type given wins over the setup's
    rec, _ = train._parse(0, raw_record(camera_position=None))
    assert rec.camera_position is None
    rec, _ = train._parse(0, raw_record(camera_position=[3.0, 4.0], task_type="custom", size_category="small"))
    assert rec.camera_position.tolist() == [3.0, 4.0] and rec.task_type == "custom" and rec.size_category == "small"
    # sate_filename is accepted for sat_filename (the official eval code's name)
    rec, _ = train._parse(0, {**{k: v for k, v in raw_record().items() if k != "sat_filename"}, "sate_filename": "t.png"})
    assert rec.reference_file == "Alpha/crop_sate/t.png" and rec.query_file == "Alpha/mono/ground_001.jpg"
    assert rec.sizes_checked is False  # image checks off: sizes checked at first load
    # an angle beyond two turns is refused, naming the field
    rec, problems = train._parse(0, raw_record(relative_roll=800.0))
    assert rec is None and any(p.field == "relative_roll" for p in problems)


# ------------------------------------------------------------------------------------------ search tiling
def area(width: int, height: int, pixel_m: float, left: float = 500000.0, top: float = 4000000.0):
    from affine import Affine

    from gageo.search.raster import AreaRaster

    return AreaRaster(Path("area.tif"), None, Affine(pixel_m, 0.0, left, 0.0, -pixel_m, top), width, height, 3,
                      "uint8", 0)


@FAST
@given(length=st.integers(1, 400), side=st.integers(1, 400), overlap=st.floats(0.0, 0.95))
def test_axis_offsets_cover_the_axis(length, side, overlap):
    assume(side <= length)
    from gageo.search.grid import axis_offsets

    offsets = axis_offsets(length, side, overlap)
    assert offsets[0] == 0 and offsets[-1] == length - side
    assert offsets == sorted(set(offsets))
    step = max(1, math.floor(side * (1 - overlap) + 1e-9))
    assert all(b - a <= step for a, b in zip(offsets, offsets[1:]))      # no gap: neighbours overlap enough
    assert all(b - a == step for a, b in zip(offsets[:-2], offsets[1:-1]))  # a regular step but the last
    covered = np.zeros(length, bool)
    for o in offsets:
        covered[o:o + side] = True
    assert covered.all()


def test_axis_offsets_by_hand_and_errors():
    from gageo.search.grid import axis_offsets

    assert axis_offsets(10, 4, 0.5) == [0, 2, 4, 6]
    assert axis_offsets(11, 4, 0.5) == [0, 2, 4, 6, 7]       # the last moved back flush with the end
    assert axis_offsets(10, 4, 0.0) == [0, 4, 6]
    assert axis_offsets(10, 10, 0.3) == [0]
    assert axis_offsets(100, 10, 0.7) == list(range(0, 91, 3))  # floor(10 * 0.3 + 1e-9) = 3, not 2
    with pytest.raises(ValueError, match="overlap"):
        axis_offsets(10, 4, 1.0)
    with pytest.raises(ValueError, match="overlap"):
        axis_offsets(10, 4, -0.1)
    with pytest.raises(ValueError, match="exceeds"):
        axis_offsets(10, 11, 0.5)


@FAST
@given(pixel_m=st.sampled_from([0.1, 0.3, 0.5, 0.75, 1.0, 2.0]), model_side=st.sampled_from([56, 112, 518]),
       gsd=st.sampled_from([0.3, 0.75, 1.2]), overlap=st.sampled_from([0.0, 0.25, 0.5]),
       cells=st.tuples(st.floats(1.0, 3.5), st.floats(1.0, 3.5)))
def test_windows_cover_the_raster_at_any_ground_resolution(pixel_m, model_side, gsd, overlap, cells):
    from gageo.search.grid import window_grid, window_side_px
    from gageo.search.raster import apply

    window_m = model_side * gsd
    side = round(window_m / pixel_m)
    assume(1 <= side <= 600)
    width, height = max(side, int(side * cells[0])), max(side, int(side * cells[1]))
    raster = area(width, height, pixel_m)
    assert window_side_px(raster, model_side, gsd) == side
    windows = window_grid(raster, model_side, side, overlap)
    covered = np.zeros((height, width), bool)
    for w in windows:
        assert 0 <= w.col_off and w.col_off + side <= width and 0 <= w.row_off and w.row_off + side <= height
        covered[w.row_off:w.row_off + side, w.col_off:w.col_off + side] = True
        # model pixel (0, 0) -> the window's top-left raster corner; (S, S) -> its bottom-right corner
        assert apply(w.model_transform, 0, 0) == pytest.approx(apply(raster.transform, w.col_off, w.row_off), abs=1e-6)
        assert apply(w.model_transform, model_side, model_side) == pytest.approx(
            apply(raster.transform, w.col_off + side, w.row_off + side), abs=1e-6)
        # the window's centre maps to the centre of its raster pixels, whatever the ground resolution
        centre = apply(w.model_transform, model_side / 2, model_side / 2)
        assert centre == pytest.approx(apply(raster.transform, w.col_off + side / 2, w.row_off + side / 2), abs=1e-6)
        # its footprint is side x pixel size metres a side (window_m up to half a pixel of rounding)
        left, bottom, right, top = w.map_box()
        assert right - left == pytest.approx(side * pixel_m) and top - bottom == pytest.approx(side * pixel_m)
        assert abs((right - left) - window_m) <= pixel_m / 2 + 1e-9
        # model pixel <-> map round trip through the window's transform
        x, y = apply(w.model_transform, 13.25, 40.5)
        assert apply(~w.model_transform, x, y) == pytest.approx((13.25, 40.5), abs=1e-6)
    assert covered.all()
    assert [w.index for w in windows] == list(range(len(windows)))
    # row-major: grid rows north to south
    assert all((a.grid_row, a.grid_col) < (b.grid_row, b.grid_col) for a, b in zip(windows, windows[1:]))


def test_window_side_and_errors_by_hand():
    from gageo.search.grid import window_side_px
    from gageo.search.raster import RasterError

    raster = area(400, 300, 0.5)
    assert window_side_px(raster, 112, 0.75) == 168           # 84 m / 0.5 m
    assert window_side_px(raster, 112, 0.75, window_m=50.0) == 100
    assert window_side_px(area(400, 300, 0.3), 112, 0.75) == 280  # 84 / 0.3
    with pytest.raises(ValueError, match="model_gsd_m"):
        window_side_px(raster, 112, 0.0)
    with pytest.raises(RasterError, match="smaller than one"):
        window_side_px(raster, 518, 0.75)                       # 388.5 m = 777 px > 400
    with pytest.raises(RasterError, match="under one pixel"):
        window_side_px(raster, 112, 0.75, window_m=0.2)


def test_windows_near_a_prior():
    from gageo.search.grid import window_grid, windows_near

    raster = area(300, 100, 1.0, left=0.0, top=100.0)
    windows = window_grid(raster, 100, 100, 0.0)                # three windows: x 0-100, 100-200, 200-300
    assert len(windows) == 3
    assert [w.index for w in windows_near(windows, (50.0, 50.0), 10.0)] == [0]
    assert [w.index for w in windows_near(windows, (150.0, 50.0), 60.0)] == [0, 1, 2]
    assert [w.index for w in windows_near(windows, (250.0, 50.0), 49.0)] == [2]
    with pytest.raises(ValueError, match="radius"):
        windows_near(windows, (0.0, 0.0), 0.0)


@FAST
@given(cx=st.floats(0, 1), cy=st.floats(0, 1), w=st.floats(0, 1.5), h=st.floats(0, 1.5),
       pixel_m=st.sampled_from([0.3, 0.75, 2.0]))
def test_box_to_map_is_clipped_to_the_window(cx, cy, w, h, pixel_m):
    from affine import Affine

    from gageo.search.geometry import box_to_map

    s = 112
    transform = Affine(pixel_m, 0, 1000.0, 0, -pixel_m, 5000.0)
    x0, y0, x1, y1 = box_to_map((cx, cy, w, h), s, transform)
    left, right, bottom, top = 1000.0, 1000.0 + s * pixel_m, 5000.0 - s * pixel_m, 5000.0
    assert left - 1e-6 <= x0 <= x1 <= right + 1e-6 and bottom - 1e-6 <= y0 <= y1 <= top + 1e-6
    px1, px2 = min(max((cx - w / 2) * s, 0), s), min(max((cx + w / 2) * s, 0), s)
    py1, py2 = min(max((cy - h / 2) * s, 0), s), min(max((cy + h / 2) * s, 0), s)
    assert (x0, x1) == pytest.approx((1000 + px1 * pixel_m, 1000 + px2 * pixel_m), abs=1e-6)
    assert (y0, y1) == pytest.approx((5000 - py2 * pixel_m, 5000 - py1 * pixel_m), abs=1e-6)  # y up: rows down


@FAST
@given(yaw=st.floats(-180, 180), pitch=st.floats(-60, 60))
def test_heading_of_a_level_camera_is_yaw_plus_90(yaw, pitch):
    """Camera frame z = optical axis; a level camera (pitch 90 in the Euler angles) looks along the
    satellite x-y plane at yaw from east towards south; clockwise from north that is yaw + 90."""
    from gageo.search.geometry import heading_from_rotation_deg

    r = np.array(euler(yaw, 90.0, 0.0))
    heading = heading_from_rotation_deg(r)
    assert heading is not None and 0 <= heading < 360
    diff = (heading - (yaw + 90)) % 360
    assert min(diff, 360 - diff) == pytest.approx(0, abs=1e-6)
    # looking straight down (optical axis = satellite z): no heading
    assert heading_from_rotation_deg(np.eye(3)) is None
    # the axis (east, south) = R[0, 2], R[1, 2]: east -> 90, south -> 180, west -> 270, north -> 0
    for axis, expected in (((1, 0), 90.0), ((0, 1), 180.0), ((-1, 0), 270.0), ((0, -1), 0.0)):
        m = np.zeros((3, 3))
        m[0, 2], m[1, 2] = axis
        assert heading_from_rotation_deg(m) == expected


def test_polygon_iou_and_merge_by_hand():
    from shapely.geometry import box

    from gageo.search.geometry import Candidate, merge_candidates, polygon_iou

    a, b, c = box(0, 0, 2, 2), box(1, 0, 3, 2), box(10, 10, 11, 11)
    assert polygon_iou(a, b) == pytest.approx(2 / 6) and polygon_iou(b, a) == pytest.approx(2 / 6)
    assert polygon_iou(a, c) == 0.0 and polygon_iou(a, None) == 0.0 and polygon_iou(a, box(2, 0, 4, 2)) == 0.0
    assert polygon_iou(a, a) == 1.0

    def cand(score, geom, window):
        return Candidate(score, geom, geom.bounds, (0.0, 0.0), None, window, (0, 0, 1, 1))

    cands = [cand(0.5, a, 0), cand(0.9, b, 1), cand(0.7, c, 2), cand(0.9, box(1, 0, 3, 2.1), 3)]
    # IoU(a, b) = 1/3: merged at nms 0.3, kept at 0.4; the two near-equal b's always merge (window order)
    merged = merge_candidates(cands, nms_iou=0.3)
    assert [(k.window, k.merged) for k in merged] == [(1, 2), (2, 0)]
    assert [(k.window, k.merged) for k in merge_candidates(cands, nms_iou=0.34)] == [(1, 1), (2, 0), (0, 0)]
    assert [k.window for k in merge_candidates(cands, nms_iou=2 / 6)] == [1, 2]   # >= : exactly 1/3 merges
    assert len(merge_candidates(cands, nms_iou=0.3, top_k=1)) == 1
