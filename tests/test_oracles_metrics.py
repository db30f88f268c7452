"""Hand-computed oracles at and just beside every metric threshold, with the official float32 rules (issue 32).

``tests/test_metric_thresholds.py`` pins Acc@50 / Acc@75 on exact IoUs and a few mAcc counts. Here: each of
the ten mAcc thresholds from both sides (an IoU equal to the float32 threshold is a hit, the float32 value
just below it is not); the precision of each comparison (mAcc compares the IoU rounded to float32 with
float32 thresholds, Acc@50 / Acc@75 compare the float64 IoU), shown by IoUs that differ between the two:
220/400 (float64 0.55 < the 0.55000001 threshold, float32 equal to it) and 33546240/67092481 (0.5 - 7.5e-9:
not an Acc@50 hit, but one mAcc hit); the mask rules at their thresholds (prob > 0.5, gt > 0, empty
masks); the rotation clip at +-(1 - 1e-7) from both sides on the float32 trace; the position error; and
``GeoLocMetrics`` bookkeeping (flags, clipping, groups). Thresholds and float32 roundings are derived here
with ``struct`` (plain Python), never read from the code under test.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
import torch

from gageo.metrics import GeoLocMetrics
from gageo.metrics.functional import (
    DET_THRESHOLDS,
    mask_metrics,
    per_sample_metrics,
    position_error_px,
    rotation_error_deg,
    summarize_samples,
)


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (plain Python)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def below32(x: float) -> float:
    """The float32 just below the float32 ``x`` (positive ``x``)."""
    bits = struct.unpack("<I", struct.pack("<f", x))[0]
    return struct.unpack("<f", struct.pack("<I", bits - 1))[0]


# The official thresholds, np.arange(0.5, 1.0, 0.05, dtype=float32), as numpy fills them: the first two
# values 0.5 and float32(0.55), then start + k * delta in float32 with delta = float32(0.55) - 0.5 (not the
# float32 nearest 0.5 + 0.05 k: the fourth is 0.65000004, not 0.64999998)
DELTA = f32(f32(0.55) - 0.5)
THRESHOLDS = [0.5, f32(0.55)] + [f32(0.5 + f32(k * DELTA)) for k in range(2, 10)]
EMPTY = np.zeros((1, 4, 4), np.float32)


def test_the_threshold_rule_itself():
    assert [float(t) for t in DET_THRESHOLDS] == THRESHOLDS
    assert THRESHOLDS[0] == 0.5 and THRESHOLDS[5] > 0.75 and THRESHOLDS[9] > 0.95
    assert THRESHOLDS[1] == 0.550000011920929 and THRESHOLDS[2] == 0.6000000238418579
    assert THRESHOLDS[3] == 0.6500000357627869 != f32(0.65)


def iou_exactly(t: float):
    """Boxes whose official IoU is exactly the float32 value t (S = 64, gt (0,0,32,32), prediction
    (0,0,32,32t)): the pixel corners (cx -+ w/2) S are exact, inter 1024 t, union 1024."""
    pred = np.array([[0.25, t / 4, 0.5, t / 2]], np.float64)
    return pred, np.array([[0, 0, 32, 32]], np.float32)


def values_of(pred, gt, size=64, mask_prob=EMPTY, gt_mask=EMPTY, **pose):
    return per_sample_metrics(pred, gt, mask_prob, gt_mask, size, **pose)


@pytest.mark.parametrize("k", range(10))
def test_each_macc_threshold_from_both_sides(k):
    on = values_of(*iou_exactly(THRESHOLDS[k]))
    assert on["det_iou"].tolist() == [THRESHOLDS[k]]
    assert on["det_hits"].tolist() == [k + 1]
    under = values_of(*iou_exactly(below32(THRESHOLDS[k])))
    assert under["det_iou"].tolist() == [below32(THRESHOLDS[k])]
    assert under["det_hits"].tolist() == [k]
    # Acc@50 / Acc@75 on the same IoUs: >= 0.5 / >= 0.75 in float64
    for value, out in ((THRESHOLDS[k], on), (below32(THRESHOLDS[k]), under)):
        assert out["acc50"].tolist() == [float(value >= 0.5)]
        assert out["acc75"].tolist() == [float(value >= 0.75)]


def test_acc_thresholds_from_both_sides():
    # exactly 0.75 is an Acc@75 hit but not the float32 "0.75" mAcc threshold (0.75000006)
    exact = values_of(*iou_exactly(0.75))
    assert (exact["acc75"].tolist(), exact["det_hits"].tolist()) == ([1.0], [5])
    low = values_of(*iou_exactly(below32(0.75)))  # 0.74999994
    assert (low["acc50"].tolist(), low["acc75"].tolist(), low["det_hits"].tolist()) == ([1.0], [0.0], [5])
    half = values_of(*iou_exactly(0.5))
    assert (half["acc50"].tolist(), half["acc75"].tolist(), half["det_hits"].tolist()) == ([1.0], [0.0], [1])
    under = values_of(*iou_exactly(below32(0.5)))
    assert (under["acc50"].tolist(), under["det_hits"].tolist()) == ([0.0], [0])
    full = values_of(*iou_exactly(1.0))
    assert (full["acc50"].tolist(), full["acc75"].tolist(), full["det_hits"].tolist()) == ([1.0], [1.0], [10])
    zero = values_of(np.array([[0.75, 0.75, 0.25, 0.25]]), np.array([[0, 0, 32, 32]], np.float32))
    assert (zero["det_iou"].tolist(), zero["acc50"].tolist(), zero["det_hits"].tolist()) == ([0.0], [0.0], [0])


def test_macc_compares_in_float32_so_a_float64_055_is_a_hit():
    """gt (0,0,20,20), prediction (0,0,20,11) at S = 64 (dyadic normalised values): IoU = 220 / 400, the
    float64 nearest 0.55 (0.55000000000000004), below the float32 threshold 0.550000011920929 in float64,
    equal to it in float32 -> 2 hits (a float64 comparison would give 1)."""
    pred = np.array([[10 / 64, 5.5 / 64, 20 / 64, 11 / 64]])
    out = values_of(pred, np.array([[0, 0, 20, 20]], np.float32))
    assert out["det_iou"].tolist() == [220 / 400] and 220 / 400 < THRESHOLDS[1] and f32(220 / 400) == THRESHOLDS[1]
    assert out["det_hits"].tolist() == [2]


def test_acc50_compares_in_float64_so_a_hair_under_half_misses():
    """S = 8192, gt (0,0,8191,8191), prediction (0,0,8190,4096) inside it: IoU = 33546240 / 67092481 =
    0.5 - 1/134184962 (0.5 - 7.45e-9), which rounds to 0.5 in float32: no Acc@50 hit (float64 >= 0.5),
    but one mAcc hit (float32 >= 0.5). The masks need not be S x S here (4 x 4 empty ones)."""
    pred = np.array([[4095 / 8192, 2048 / 8192, 8190 / 8192, 4096 / 8192]])
    out = values_of(pred, np.array([[0, 0, 8191, 8191]], np.float32), size=8192)
    iou = 33546240 / 67092481
    assert out["det_iou"].tolist() == [iou] and iou < 0.5 and f32(iou) == 0.5
    assert (out["acc50"].tolist(), out["det_hits"].tolist()) == ([0.0], [1])
    # the same at Acc@75: 0.75 - 1/(4 * 67092481): prediction (0,0,8191,6143.25) is not dyadic-safe, so
    # build it from integers: gt 8191 x 8191, prediction 8191 x 6143 -> 6143 / 8191 = 0.74997 (clearly under)
    pred75 = np.array([[8191 / 2 / 8192, 6143 / 2 / 8192, 8191 / 8192, 6143 / 8192]])
    out75 = values_of(pred75, np.array([[0, 0, 8191, 8191]], np.float32), size=8192)
    assert out75["acc75"].tolist() == [0.0] and out75["acc50"].tolist() == [1.0]


# ------------------------------------------------------------------------------------------------ masks
def test_mask_thresholds_prob_above_half_and_gt_above_zero():
    prob = np.zeros((1, 2, 4), np.float32)
    gt = np.zeros((1, 2, 4), np.float32)
    prob[0, 0] = [0.5, 0.5000001, 0.9, 0.0]   # only > 0.5 is foreground: cells 1 and 2
    gt[0, 0] = [1.0, 0.25, 0.0, 0.0]          # any gt > 0 is foreground: cells 0 and 1
    gt[0, 1, 3] = 1e-6
    out = values_of(*iou_exactly(1.0), mask_prob=prob, gt_mask=gt)
    # pred {(0,1), (0,2)}, gt {(0,0), (0,1), (1,3)}: inter 1, union 4, Dice 2/5, AAE 1
    assert out["mask_iou"].tolist() == [0.25] and out["mask_dice"].tolist() == [0.4] and out["mask_aae"].tolist() == [1.0]
    # centroids (x, y): pred (1.5, 0), gt ((0 + 1 + 3) / 3, 1/3)
    assert out["mask_me"].tolist() == [pytest.approx(math.hypot(1.5 - 4 / 3, 1 / 3), rel=1e-12)]


def test_empty_mask_conventions():
    a = np.zeros((3, 3, 5), bool)
    b = np.zeros((3, 3, 5), bool)
    a[1, 0, 0] = True                 # sample 1: gt empty, pred 1 px
    b[2, 2, 4] = True                 # sample 2: pred empty, gt 1 px
    out = mask_metrics(a, b)
    diagonal = math.hypot(3, 5)
    assert out["mask_iou"].tolist() == [1.0, 0.0, 0.0] and out["mask_dice"].tolist() == [1.0, 0.0, 0.0]
    assert out["mask_aae"].tolist() == [0.0, 1.0, 1.0]
    assert out["mask_me"].tolist() == [diagonal, diagonal, diagonal]
    with pytest.raises(ValueError, match="must both be"):
        mask_metrics(a, b[:, :2])


def test_mask_centroid_uses_columns_for_x_and_rows_for_y():
    pred = np.zeros((1, 4, 8), bool)
    gt = np.zeros((1, 4, 8), bool)
    pred[0, 1, 6] = True   # (x, y) = (6, 1)
    gt[0, 3, 2] = True     # (2, 3)
    assert mask_metrics(pred, gt)["mask_me"].tolist() == [math.hypot(4, 2)]


# --------------------------------------------------------------------------------------------- rotation
def rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def official_angle(theta: float) -> float:
    """Identity vs Rz(theta) with the float32 trace (c + c) + 1, then the float64 clip and arccos."""
    c = f32(math.cos(theta))
    trace = f32(f32(c + c) + 1.0)
    cos = min(max((trace - 1.0) / 2.0, -1.0 + 1e-7), 1.0 - 1e-7)
    return math.degrees(math.acos(cos))


@pytest.mark.parametrize("theta", [0.0, 1e-4, 5e-4, 1e-3, 0.5, math.pi / 2, 3.0, math.pi - 1e-3, math.pi - 1e-4, math.pi])
def test_rotation_error_clip_from_both_sides(theta):
    got = rotation_error_deg(np.eye(3)[None], rz(theta)[None])
    assert got.tolist() == [pytest.approx(official_angle(theta), abs=1e-9)]


def test_rotation_clip_values():
    floor = math.degrees(math.acos(1 - 1e-7))   # 0.0256 deg: identical rotations
    ceil = math.degrees(math.acos(-1 + 1e-7))
    assert rotation_error_deg(np.eye(3)[None], np.eye(3)[None])[0] == pytest.approx(floor, abs=1e-12)
    assert rotation_error_deg(np.eye(3)[None], rz(math.pi)[None])[0] == pytest.approx(ceil, abs=1e-9)
    # 1e-3 rad: cos = 1 - 5e-7, inside the clip: the angle itself (to float32 trace precision)
    assert rotation_error_deg(np.eye(3)[None], rz(1e-3)[None])[0] > floor
    # the product is pred^T gt: pred Rz(0.2), gt Rz(0.9) -> 0.7 rad
    assert rotation_error_deg(rz(0.2)[None], rz(0.9)[None])[0] == pytest.approx(math.degrees(0.7), abs=1e-4)
    # several samples at once, one product each
    both = rotation_error_deg(np.stack([np.eye(3), rz(0.2)]), np.stack([rz(math.pi / 2), rz(0.9)]))
    assert both.tolist() == [pytest.approx(90.0, abs=1e-4), pytest.approx(math.degrees(0.7), abs=1e-4)]


def test_position_error_px():
    # float32 norm x S: (3/16, 4/16) -> 5/16 x 48 = 15; a second sample on the spot
    errors = position_error_px(np.array([[0.0, 0.0], [0.5, 0.5]]), np.array([[0.1875, 0.25], [0.5, 0.5]]), 48)
    assert errors.tolist() == [15.0, 0.0] and errors.dtype == np.float64
    # non-dyadic: the float32 norm of the float32 difference
    err = position_error_px(np.array([[0.1, 0.2]]), np.array([[0.4, 0.6]]), 518)[0]
    dx, dy = f32(f32(0.4) - f32(0.1)), f32(f32(0.6) - f32(0.2))
    assert err == pytest.approx(math.hypot(dx, dy) * 518, rel=1e-6)


# ---------------------------------------------------------------------------------- per-sample pose flags
def test_pose_flags_select_the_samples():
    pred, gt = iou_exactly(1.0)
    pred, gt = np.repeat(pred, 3, 0), np.repeat(gt, 3, 0)
    masks = np.zeros((3, 4, 4), np.float32)
    out = per_sample_metrics(pred, gt, masks, masks, 64,
                             pred_rotation=np.stack([np.eye(3)] * 3), gt_rotation=np.stack([rz(math.pi / 2)] * 3),
                             has_rotation=np.array([True, False, True]),
                             pred_position=np.zeros((3, 2)), gt_position=np.array([[0.75, 0.0], [0.0, 0.25], [0.0, 0.5]]),
                             has_pose=np.array([False, True, True]))
    assert out["rot_err_deg"][[0, 2]].tolist() == [pytest.approx(90.0, abs=1e-4)] * 2 and math.isnan(out["rot_err_deg"][1])
    assert math.isnan(out["pos_err_px"][0]) and out["pos_err_px"][1:].tolist() == [16.0, 32.0]
    # without flags every sample counts; with no pose inputs everything is NaN
    all_in = per_sample_metrics(pred, gt, masks, masks, 64, pred_position=np.zeros((3, 2)),
                                gt_position=np.array([[0.75, 0.0], [0.0, 0.25], [0.0, 0.5]]))
    assert all_in["pos_err_px"].tolist() == [48.0, 16.0, 32.0] and np.isnan(all_in["rot_err_deg"]).all()
    none = per_sample_metrics(pred, gt, masks, masks, 64, pred_position=np.zeros((3, 2)),
                              gt_position=np.zeros((3, 2)), has_pose=np.zeros(3, bool))
    assert np.isnan(none["pos_err_px"]).all()


# ------------------------------------------------------------------------------------------ GeoLocMetrics
def test_geoloc_update_clips_the_camera_and_thresholds_logits():
    """Two samples at S = 8: mask logits 0 (prob 0.5, background) and 1e-3 (foreground); camera GT (1.5,
    0.5) clipped to (1, 0.5) before the error; has_pose / has_rotation per sample; a label outside the known
    ones counts overall only; a group with no sample is not reported."""
    size = 8
    target = torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.25, 0.25, 0.5, 0.5]])
    outputs = {"pred_boxes": target[:, None].clone(), "mask_logits": torch.zeros(2, 1, size, size),
               "position": torch.tensor([[0.5, 0.5], [0.0, 0.0]]), "rotation_matrix": torch.eye(3).expand(2, 3, 3)}
    outputs["mask_logits"][1, 0, :4, :4] = 1e-3
    gt_mask = torch.zeros(2, 1, size, size)
    gt_mask[0, 0, :2, :2] = 1
    gt_mask[1, 0, :4, :4] = 1
    batch = {"target_box": target, "target_mask": gt_mask, "camera_position": torch.tensor([[1.5, 0.5], [0.0, 0.75]]),
             "has_pose": torch.tensor([True, True]), "rotation": torch.tensor(np.stack([rz(math.pi / 2)] * 2), dtype=torch.float32),
             "has_rotation": torch.tensor([False, True]),
             "meta": {"task_type": ["drone", "helicopter"], "size_category": ["small", None]}}
    metric = GeoLocMetrics(image_size=size)
    metric.update(outputs, batch)
    result = metric.compute()
    assert result["count"] == 2 and result["acc50"] == 1.0 and result["macc"] == 1.0
    # sample 0: empty prediction vs 4 px -> IoU 0, AAE 4; sample 1: exact 16 px -> IoU 1, AAE 0
    assert (result["mask_miou"], result["aae"]) == (0.5, 2.0)
    assert result["me"] == pytest.approx((math.hypot(size, size) + 0.0) / 2)
    assert result["pos_err"] == pytest.approx((0.5 * size + 0.75 * size) / 2)   # (1, 0.5) - (0.5, 0.5): 0.5
    assert result["rot_err"] == pytest.approx(90.0, abs=1e-4)                   # sample 1 only
    assert result["task/drone/count"] == 1 and "task/ground/count" not in result
    assert result["task/drone/mask_miou"] == 0.0 and math.isnan(result["task/drone/rot_err"])
    assert "size/small/count" in result and "size/medium/count" not in result
    assert result["task×size/drone/small/count"] == 1
    # no flags in the batch: every sample has pose and rotation
    metric2 = GeoLocMetrics(image_size=size, group_keys=(), camera_diagnostics=False)  # official names only
    metric2.update(outputs, {k: v for k, v in batch.items() if k not in ("has_pose", "has_rotation", "meta")})
    again = metric2.compute()
    assert again["rot_err"] == pytest.approx(90.0, abs=1e-4) and set(again) == {
        "macc", "acc75", "acc50", "box_miou", "mask_miou", "mdice", "aae", "me", "rot_err", "pos_err", "count"}


def test_geoloc_argument_checks():
    metric = GeoLocMetrics(image_size=4)
    ok_out = {"pred_boxes": torch.rand(1, 1, 4) * 0.5 + 0.25, "mask_logits": torch.zeros(1, 1, 4, 4)}
    ok_batch = {"target_box": torch.tensor([[0.5, 0.5, 0.5, 0.5]]), "target_mask": torch.zeros(1, 1, 4, 4)}
    with pytest.raises(KeyError, match="pred_boxes"):
        metric.update({"mask_logits": ok_out["mask_logits"]}, ok_batch)
    with pytest.raises(KeyError, match="target_mask"):
        metric.update(ok_out, {"target_box": ok_batch["target_box"]})
    with pytest.raises(ValueError, match=r"\[B,Q,4\]"):
        metric.update({**ok_out, "pred_boxes": torch.rand(1, 4)}, ok_batch)
    with pytest.raises(TypeError, match="update_samples"):
        metric.update(ok_out, None)
    with pytest.raises(ValueError, match="no known labels"):
        GeoLocMetrics(image_size=4, group_keys=("weather",))
    with pytest.raises(ValueError, match="labels for 1 samples"):
        metric.update(ok_out, {**ok_batch, "meta": {"task_type": ["drone", "ground"]}})
    custom = GeoLocMetrics(image_size=4, group_keys=("weather",), group_values={"weather": ("rain", "sun")})
    custom.update(ok_out, {**ok_batch, "meta": {"weather": ["sun"]}})
    result = custom.compute()
    assert result["weather/sun/count"] == 1 and "weather/rain/count" not in result
    # target masks given as [B,H,W] work the same as [B,1,H,W]
    flat = GeoLocMetrics(image_size=4, group_keys=())
    flat.update(ok_out, {**ok_batch, "target_mask": torch.zeros(1, 4, 4)})
    assert flat.compute()["mask_miou"] == 1.0


def test_summary_groups_and_pose_means_by_hand():
    pred, gt = iou_exactly(0.5)
    pred2, gt2 = iou_exactly(1.0)
    values = per_sample_metrics(np.concatenate([pred, pred2, pred2]), np.concatenate([gt, gt2, gt2]),
                                np.zeros((3, 4, 4)), np.zeros((3, 4, 4)), 64,
                                pred_position=np.zeros((3, 2)), gt_position=np.array([[0.25, 0.0], [0.0, 0.5], [0, 0]]),
                                has_pose=np.array([True, True, False]))
    summary = summarize_samples(values, {"task_type": ["ground", "drone", "drone"], "shape_category": ["regular"] * 3})
    assert list(summary) == ["overall", "task/drone", "task/ground", "shape/regular", "task×shape/drone/regular",
                             "task×shape/ground/regular"]
    assert summary["overall"]["det_avg_acc"] == pytest.approx((1 + 10 + 10) / 30)
    assert summary["overall"]["pos_err_px"] == pytest.approx((16 + 32) / 2)
    assert summary["task/drone"]["pos_err_px"] == 32.0 and summary["task/ground"]["det_acc50"] == 1.0
    assert summary["task/ground"]["det_acc75"] == 0.0 and summary["task/drone"]["count"] == 2
    assert "rotation_error_deg" not in summary["overall"]


def test_summary_labels_compare_as_python_values():
    """A label matches a group value by Python ``==``, as the official ``r[key] == value``: an integer label
    1 (a record file that stored a number) is not the group "1", whatever the other labels are."""
    pred, gt = iou_exactly(0.5)
    pred2, gt2 = iou_exactly(1.0)
    values = per_sample_metrics(np.concatenate([pred, pred2, pred2]), np.concatenate([gt, gt2, gt2]),
                                np.zeros((3, 4, 4)), np.zeros((3, 4, 4)), 64)
    group_values = {"task_type": ("drone",), "size_category": ("1", "2"), "shape_category": ()}
    summary = summarize_samples(values, {"task_type": ["drone"] * 3, "size_category": [1, "1", "2"]}, group_values)
    assert list(summary) == ["overall", "task/drone", "size/1", "size/2", "task×size/drone/1", "task×size/drone/2"]
    assert summary["size/1"]["count"] == 1 and summary["size/1"]["det_miou"] == 1.0
    assert summary["task×size/drone/2"]["count"] == 1 and summary["overall"]["count"] == 3


# ------------------------------------------------------------------------- input precision and dtypes
def test_masks_of_any_dtype_count_pixels_not_values():
    """``mask_metrics`` takes any mask whose non-zero pixels are foreground: uint8 0 / 255 masks (as read
    from a PNG) give the values of the boolean masks, not sums of 255s."""
    pred = np.zeros((1, 4, 4), np.uint8)
    gt = np.zeros((1, 4, 4), np.uint8)
    pred[0, 0, :2] = 255   # 2 px
    gt[0, 0, :] = 255      # 4 px, 2 shared
    out = mask_metrics(pred, gt)
    assert (out["mask_iou"][0], out["mask_dice"][0], out["mask_aae"][0]) == (0.5, 2 * 2 / 6, 2.0)
    assert out["mask_me"][0] == 1.0  # centroids (0.5, 0) and (1.5, 0)
    both = mask_metrics(pred.astype(bool), gt.astype(bool))
    assert all(both[k].tolist() == out[k].tolist() for k in out)


def test_single_pixel_masks():
    """Union and total of one pixel: the shared pixel gives IoU = Dice = 1; one pixel against an empty
    mask gives 0 and the diagonal."""
    one = np.zeros((2, 4, 4), bool)
    one[:, 1, 2] = True
    empty_gt = one.copy()
    empty_gt[1] = False
    out = mask_metrics(one, empty_gt)
    assert out["mask_iou"].tolist() == [1.0, 0.0] and out["mask_dice"].tolist() == [1.0, 0.0]
    assert out["mask_aae"].tolist() == [0.0, 1.0] and out["mask_me"].tolist() == [0.0, math.hypot(4, 4)]


def test_float64_rotation_inputs_are_rounded_to_float32_first():
    """A float64 prediction Rz(1e-3) against the identity: the official rule rounds it to float32
    (cos 1e-3 = 1 - 5e-7 becomes 1 - 8 x 2^-24) before the product and trace: 0.05600 deg, not the
    float64 0.05730."""
    got = rotation_error_deg(rz(1e-3)[None], np.eye(3)[None])[0]
    assert got == pytest.approx(official_angle(1e-3), abs=1e-9)
    assert abs(got - math.degrees(1e-3)) > 1e-3
    c32 = f32(math.cos(1e-3))
    assert got == pytest.approx(math.degrees(math.acos(((c32 + c32) + 1.0 - 1.0) / 2.0)), abs=1e-9)


def test_float64_positions_are_rounded_to_float32_first():
    """0.1 + 1e-9 and 0.1 are the same float32: the official position error is exactly 0 (float64 would
    leave 5e-7 px); likewise with the float64 value on the GT side."""
    near = np.array([[0.1 + 1e-9, 0.2]])
    exact = np.array([[0.1, 0.2]])
    assert position_error_px(near, exact, 518).tolist() == [0.0]
    assert position_error_px(exact, near, 518).tolist() == [0.0]


def test_pose_needs_both_prediction_and_ground_truth():
    pred, gt = iou_exactly(1.0)
    out = per_sample_metrics(pred, gt, EMPTY, EMPTY, 64, pred_rotation=np.eye(3)[None], pred_position=np.zeros((1, 2)))
    assert np.isnan(out["rot_err_deg"]).all() and np.isnan(out["pos_err_px"]).all()
    out = per_sample_metrics(pred, gt, EMPTY, EMPTY, 64, gt_rotation=np.eye(3)[None], gt_position=np.zeros((1, 2)))
    assert np.isnan(out["rot_err_deg"]).all() and np.isnan(out["pos_err_px"]).all()


def test_pose_flags_may_be_integers_columns_or_absent():
    """Flags 1 / 0 (an integer tensor) and [N, 1] columns select like booleans; no rotation flag means
    every sample counts."""
    pred, gt = iou_exactly(1.0)
    pred, gt = np.repeat(pred, 3, 0), np.repeat(gt, 3, 0)
    masks = np.zeros((3, 4, 4), np.float32)
    pose = {"pred_rotation": np.stack([np.eye(3)] * 3), "gt_rotation": np.stack([rz(math.pi / 2)] * 3),
            "pred_position": np.zeros((3, 2)), "gt_position": np.array([[0.75, 0.0], [0.0, 0.25], [0.0, 0.5]])}
    quarter = pytest.approx(90.0, abs=1e-4)
    every = per_sample_metrics(pred, gt, masks, masks, 64, **pose)
    assert every["rot_err_deg"].tolist() == [quarter] * 3 and every["pos_err_px"].tolist() == [48.0, 16.0, 32.0]
    for rot_flags, pos_flags in ((np.array([0, 1, 1]), np.array([1, 1, 0])),
                                 (np.array([[False], [True], [True]]), np.array([[True], [True], [False]]))):
        out = per_sample_metrics(pred, gt, masks, masks, 64, has_rotation=rot_flags, has_pose=pos_flags, **pose)
        assert math.isnan(out["rot_err_deg"][0]) and out["rot_err_deg"][1:].tolist() == [quarter] * 2
        assert out["pos_err_px"][:2].tolist() == [48.0, 16.0] and math.isnan(out["pos_err_px"][2])


def test_numpy_inputs_keep_integer_and_bool_dtypes():
    """Only reduced-precision floats are widened (to float32): integers stay exact (2^24 + 1 is not a
    float32), booleans stay booleans, float64 stays float64."""
    from gageo.metrics.geoloc import _numpy

    big = _numpy(torch.tensor([2**24 + 1]))
    assert big.dtype == np.int64 and big.tolist() == [2**24 + 1]
    assert _numpy(torch.tensor([True, False])).dtype == np.bool_
    assert _numpy(torch.tensor([0.1], dtype=torch.float64)).tolist() == [0.1]
    half = _numpy(torch.tensor([0.1], dtype=torch.bfloat16))
    assert half.dtype == np.float32 and half.tolist() == [f32(0.10009765625)]
    assert _numpy([1, 2]).tolist() == [1, 2]


def test_geoloc_argument_messages():
    metric = GeoLocMetrics(image_size=4)
    ok_out = {"pred_boxes": torch.full((1, 1, 4), 0.5), "mask_logits": torch.zeros(1, 1, 4, 4)}
    ok_batch = {"target_box": torch.tensor([[0.5, 0.5, 0.5, 0.5]]), "target_mask": torch.zeros(1, 1, 4, 4)}
    with pytest.raises(TypeError, match=r"^GeoLocMetrics\.update takes \(outputs, batch\); use update_samples"):
        metric.update(ok_out, None)
    with pytest.raises(ValueError, match=r"mask_logits \[B,Q,H,W\]; got \(1, 1, 4\) and \(1, 4, 4\)"):
        metric.update({**ok_out, "mask_logits": torch.zeros(1, 4, 4)}, ok_batch)
