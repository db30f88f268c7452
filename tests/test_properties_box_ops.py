"""Properties of ``gageo.box_ops`` (hypothesis), plus the edge cases a property cannot reach, by hand.

Torch ops (criterion / matcher): cxcywh -> xyxy against the inverse written here; element-wise IoU / GIoU
symmetric, in [0, 1] / (-1, IoU], invariant to translation and scale, equal to an exact rational IoU
(``fractions.Fraction``) of the same boxes. Numpy ops (official evaluator): float32 corners step by step,
clipping to [0, S-1], sanitising (re-ordered corners, the 1-px minimum capped at S-1), the float64 IoU over
float32 areas + 1e-16. Every expected value is computed here with plain Python, never by the code under test.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gageo.box_ops import (
    box_cxcywh_to_xyxy,
    box_iou_and_giou,
    box_iou_px,
    clip_xyxy,
    cxcywh_norm_to_xyxy_px,
    evaluator_box_iou,
    sanitize_xyxy,
)

# derandomized and without an example database: the same examples every run (also under mutmut)
FAST = settings(max_examples=40, deadline=None, derandomize=True, database=None)
# dyadic coordinates (k / 64): every float32 / float64 step below is exact
dyadic = st.integers(0, 64).map(lambda k: k / 64)
coord = st.floats(0.0, 100.0, allow_nan=False, width=32)
size = st.floats(0.5, 50.0, allow_nan=False, width=32)


@st.composite
def xyxy_box(draw, lo=0.0, hi=100.0):
    x1, y1 = draw(st.floats(lo, hi - 1)), draw(st.floats(lo, hi - 1))
    w, h = draw(st.floats(0.25, hi - x1)), draw(st.floats(0.25, hi - y1))
    return [x1, y1, x1 + w, y1 + h]


def exact_iou(a, b) -> Fraction:
    """IoU of two xyxy boxes in exact rational arithmetic."""
    a, b = [Fraction(v) for v in a], [Fraction(v) for v in b]
    iw = max(Fraction(0), min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(Fraction(0), min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union


def exact_giou(a, b) -> Fraction:
    a, b = [Fraction(v) for v in a], [Fraction(v) for v in b]
    enclose = (max(a[2], b[2]) - min(a[0], b[0])) * (max(a[3], b[3]) - min(a[1], b[1]))
    iw = max(Fraction(0), min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(Fraction(0), min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih
    return iw * ih / union - (enclose - union) / enclose


# ------------------------------------------------------------------------------------------- torch ops
@FAST
@given(cx=coord, cy=coord, w=size, h=size)
def test_cxcywh_to_xyxy_round_trip(cx, cy, w, h):
    box = torch.tensor([cx, cy, w, h], dtype=torch.float64)
    x1, y1, x2, y2 = box_cxcywh_to_xyxy(box).tolist()
    assert (x1, y1, x2, y2) == (cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h)
    # the inverse, written here: centre = mean of the corners, size = their difference
    assert (x1 + x2) / 2 == pytest.approx(cx, abs=1e-9) and (y1 + y2) / 2 == pytest.approx(cy, abs=1e-9)
    assert x2 - x1 == pytest.approx(w, abs=1e-9) and y2 - y1 == pytest.approx(h, abs=1e-9)


def test_cxcywh_to_xyxy_by_hand_any_leading_shape():
    boxes = torch.tensor([[[0.5, 0.25, 0.5, 0.25]], [[0.0, 1.0, 2.0, 4.0]]])
    assert box_cxcywh_to_xyxy(boxes).tolist() == [[[0.25, 0.125, 0.75, 0.375]], [[-1.0, -1.0, 1.0, 3.0]]]


@FAST
@given(a=xyxy_box(), b=xyxy_box(), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_iou_giou_symmetric_bounded_and_exact(a, b, dtype):
    ta, tb = torch.tensor([a], dtype=dtype), torch.tensor([b], dtype=dtype)
    iou_ab, giou_ab = box_iou_and_giou(ta, tb)
    iou_ba, giou_ba = box_iou_and_giou(tb, ta)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    assert float(iou_ab) == pytest.approx(float(iou_ba), abs=tol)
    assert float(giou_ab) == pytest.approx(float(giou_ba), abs=tol)
    assert -tol <= float(iou_ab) <= 1 + tol
    assert -1 - tol < float(giou_ab) <= float(iou_ab) + tol
    a_r = [float(torch.tensor(v, dtype=dtype)) for v in a]  # the boxes as the dtype holds them
    b_r = [float(torch.tensor(v, dtype=dtype)) for v in b]
    assert float(iou_ab) == pytest.approx(float(exact_iou(a_r, b_r)), abs=tol * 10)
    assert float(giou_ab) == pytest.approx(float(exact_giou(a_r, b_r)), abs=tol * 10)


@FAST
@given(a=xyxy_box(), b=xyxy_box(), dx=st.floats(-50, 50), dy=st.floats(-50, 50), k=st.floats(0.25, 8.0))
def test_iou_giou_invariant_to_translation_and_scale(a, b, dx, dy, k):
    ta, tb = torch.tensor([a], dtype=torch.float64), torch.tensor([b], dtype=torch.float64)
    shift = torch.tensor([dx, dy, dx, dy], dtype=torch.float64)
    base = box_iou_and_giou(ta, tb)
    for moved in (box_iou_and_giou(ta + shift, tb + shift), box_iou_and_giou(ta * k, tb * k)):
        assert float(moved[0]) == pytest.approx(float(base[0]), abs=1e-9)
        assert float(moved[1]) == pytest.approx(float(base[1]), abs=1e-9)


def test_iou_giou_by_hand():
    # nested: (0,0,2,2) in (0,0,4,4): IoU 4/16, enclosure = union -> GIoU = IoU
    # apart: (0,0,1,1), (2,0,3,1): IoU 0, enclosure 3, union 2 -> GIoU -1/3
    # side by side: (0,0,1,2), (1,0,2,2): touching, IoU 0, enclosure = union 4 -> GIoU 0
    # overlap: (0,0,2,2), (1,1,3,3): inter 1, union 7, enclosure 9 -> IoU 1/7, GIoU 1/7 - 2/9
    # apart diagonally: (0,0,1,1), (3,4,4,5): enclosure 4 x 5 = 20, union 2 -> -18/20
    a = torch.tensor([[0, 0, 2, 2], [0, 0, 1, 1], [0, 0, 1, 2], [0, 0, 2, 2], [0, 0, 1, 1]], dtype=torch.float64)
    b = torch.tensor([[0, 0, 4, 4], [2, 0, 3, 1], [1, 0, 2, 2], [1, 1, 3, 3], [3, 4, 4, 5]], dtype=torch.float64)
    iou, giou = box_iou_and_giou(a, b)
    assert iou.tolist() == pytest.approx([0.25, 0.0, 0.0, 1 / 7, 0.0], abs=1e-15)
    assert giou.tolist() == pytest.approx([0.25, -1 / 3, 0.0, 1 / 7 - 2 / 9, -0.9], abs=1e-15)
    # shape: any leading shape, element-wise (not pairwise)
    iou2, giou2 = box_iou_and_giou(a.view(5, 1, 4), b.view(5, 1, 4))
    assert tuple(iou2.shape) == (5, 1) and tuple(giou2.shape) == (5, 1)


# ------------------------------------------------------------------------------------------- numpy ops
@FAST
@given(cx=dyadic, cy=dyadic, w=dyadic, h=dyadic, s=st.sampled_from([16, 64, 100, 518]))
def test_cxcywh_norm_to_xyxy_px_float32_steps(cx, cy, w, h, s):
    out = cxcywh_norm_to_xyxy_px(np.array([[cx, cy, w, h]]), s)
    assert out.dtype == np.float32 and out.shape == (1, 4)
    f = np.float32
    expected = [(f(cx) - f(w) / f(2)) * f(s), (f(cy) - f(h) / f(2)) * f(s),
                (f(cx) + f(w) / f(2)) * f(s), (f(cy) + f(h) / f(2)) * f(s)]
    assert out[0].tolist() == [float(v) for v in expected]
    assert out[0].tolist() == [(cx - w / 2) * s, (cy - h / 2) * s, (cx + w / 2) * s, (cy + h / 2) * s]


def test_cxcywh_norm_to_xyxy_px_rounds_each_step_in_float32():
    # 0.1 is not float32-exact: (0.1f - 0.05f) * 100f, each step rounded to float32
    out = cxcywh_norm_to_xyxy_px(np.array([0.1, 0.3, 0.1, 0.2]), 100)  # a flat [4] is reshaped to [1,4]
    f = np.float32
    half_w, half_h = f(0.1) / f(2), f(0.2) / f(2)
    expected = [(f(0.1) - half_w) * f(100), (f(0.3) - half_h) * f(100), (f(0.1) + half_w) * f(100),
                (f(0.3) + half_h) * f(100)]
    assert out.tolist() == [[float(v) for v in expected]]


@FAST
@given(box=st.lists(st.floats(-200, 300, width=32), min_size=4, max_size=4), s=st.sampled_from([16, 56, 518]))
@example(box=[1.0000001192092896, 0.0, 1.0000001192092896, 0.0], s=16)  # x1 + 1 is not a float32: rounded
def test_clip_and_sanitize(box, s):
    clipped = clip_xyxy(np.array([box]), s)
    assert clipped.dtype == np.float32
    assert clipped[0].tolist() == [min(max(v, 0.0), s - 1.0) for v in box]
    out = sanitize_xyxy(np.array([box], np.float32), s)[0].tolist()
    c = clipped[0].tolist()
    x1, x2 = min(c[0], c[2]), max(c[0], c[2])
    y1, y2 = min(c[1], c[3]), max(c[1], c[3])
    # the 1-px minimum, capped at S - 1: added in float64, the result rounded to float32
    x2 = float(np.float32(min(s - 1.0, x1 + 1.0))) if x2 <= x1 else x2
    y2 = float(np.float32(min(s - 1.0, y1 + 1.0))) if y2 <= y1 else y2
    assert out == [x1, y1, x2, y2]
    assert all(0 <= v <= s - 1 for v in out) and out[0] <= out[2] and out[1] <= out[3]
    # sanitising a sanitised box changes nothing unless it sits on the last pixel (zero width)
    again = sanitize_xyxy(np.array([out], np.float32), s)[0].tolist()
    if out[2] > out[0] and out[3] > out[1]:
        assert again == out


def test_sanitize_by_hand_edges():
    s = 16
    boxes = np.array([
        [3, 3, 3, 3],      # a point: x2 = x1 + 1, y2 = y1 + 1
        [15, 15, 20, 20],  # on the last pixel: clipped to 15, and x1 + 1 = 16 capped at 15
        [14.5, 2, 14.5, 9],  # x1 + 1 = 15.5 is capped at 15
        [13.5, 2, 13.5, 9],  # x1 + 1 = 14.5 stays (below the cap)
        [10, 2, 4, 9],     # reversed x: swapped
    ], np.float32)
    assert sanitize_xyxy(boxes, s).tolist() == [[3, 3, 4, 4], [15, 15, 15, 15], [14.5, 2, 15, 9],
                                             [13.5, 2, 14.5, 9], [4, 2, 10, 9]]
    # the 1-px minimum is added in float64 and the result rounded to float32: 0.1f + 1 -> 1.1f
    out = sanitize_xyxy(np.array([[0.1, 0.0, 0.1, 5.0]], np.float32), s)
    assert out.dtype == np.float32
    assert out[0, 2] == np.float32(float(np.float32(0.1)) + 1.0) and float(out[0, 2]) != float(np.float32(0.1)) + 1.0


@FAST
@given(a=xyxy_box(0, 60), b=xyxy_box(0, 60))
def test_box_iou_px_exact_symmetric_bounded(a, b):
    a32 = [float(np.float32(v)) for v in a]
    b32 = [float(np.float32(v)) for v in b]
    ab = box_iou_px(np.array([a32]), np.array([b32]))
    ba = box_iou_px(np.array([b32]), np.array([a32]))
    assert ab.dtype == np.float64
    assert float(ab[0]) == pytest.approx(float(ba[0]), abs=1e-15)
    # float64 intersection over float32 areas (official): identical boxes can give 1 + 2^-23
    assert 0.0 <= float(ab[0]) <= 1.0 + 2.0**-22
    assert float(ab[0]) == pytest.approx(float(exact_iou(a32, b32)), rel=1e-6, abs=1e-12)


def test_box_iou_px_float32_areas_and_epsilon_by_hand():
    # areas are float32 differences promoted to float64; the intersection is float64 of the corners
    a = np.array([[0.1, 0.2, 3.3, 4.4]], np.float32)
    b = np.array([[1.0, 1.0, 2.0, 2.0]], np.float32)
    f = np.float32
    area_a = float(f(3.3) - f(0.1)) * float(f(4.4) - f(0.2))
    inter = 1.0  # b inside a
    assert box_iou_px(a, b)[0] == inter / (area_a + 1.0 - inter + 1e-16)
    # the +1e-16 shows on small boxes: identical 0.25 x 0.25 boxes -> 0.0625 / (0.0625 + 1e-16) < 1
    tiny = np.array([[0, 0, 0.25, 0.25]], np.float32)
    assert box_iou_px(tiny, tiny)[0] == 0.0625 / (0.0625 + 1e-16) < 1.0
    # and makes empty boxes 0, not NaN; disjoint boxes 0; reversed corners have area 0 (max(0, .))
    empty = np.array([[2, 2, 2, 2]], np.float32)
    assert box_iou_px(empty, empty)[0] == 0.0
    assert box_iou_px(np.array([[0, 0, 1, 1]]), np.array([[2, 2, 3, 3]]))[0] == 0.0
    reversed_box = np.array([[4, 4, 0, 0]], np.float32)  # width, height -4: area 0, inter 0
    assert box_iou_px(reversed_box, np.array([[0, 0, 4, 4]], np.float32))[0] == 0.0
    # partial overlap in x and y: (0,0,4,4) vs (2,1,6,3): inter 2 x 2 = 4, union 16 + 8 - 4
    assert box_iou_px(np.array([[0, 0, 4, 4]]), np.array([[2, 1, 6, 3]]))[0] == 4 / (20 + 1e-16)
    # a negative width in one box only counts 0 for that area, not a negative one
    neg = np.array([[3, 0, 1, 4]], np.float32)  # width -2, height 4
    assert box_iou_px(neg, np.array([[0, 0, 4, 4]], np.float32))[0] == 0.0 / (16.0 + 1e-16)


def test_evaluator_box_iou_sanitises_the_prediction_and_clips_the_ground_truth():
    s = 16
    # prediction (cx, cy, w, h) = (1, 1, 0.5, 0.5) -> pixels (12, 12, 20, 20) -> clipped (12, 12, 15, 15)
    # ground truth (10, 10, 30, 30) -> clipped (10, 10, 15, 15): IoU 9 / 25
    iou, pred = evaluator_box_iou(np.array([[1.0, 1.0, 0.5, 0.5]]), np.array([[10, 10, 30, 30]]), s)
    assert pred.tolist() == [[12, 12, 15, 15]]
    assert iou.tolist() == [9 / (25 + 1e-16)]
    # a prediction off the image collapses to the 1-px box at the corner; a zero-width one gets 1 px
    iou, pred = evaluator_box_iou(np.array([[-1.0, -1.0, 0.25, 0.25], [0.5, 0.5, 0.0, 0.25]]),
                                  np.array([[0, 0, 2, 2], [8, 6, 9, 10]]), s)
    assert pred.tolist() == [[0, 0, 1, 1], [8, 6, 9, 10]]
    assert iou.tolist() == [1 / (4 + 1e-16), 1.0]
