"""Oracles of the camera diagnostics (``gageo.metrics.camera_diagnostics`` and their accumulation in
``GeoLocMetrics``; issue 34, issue 32's mutation tests), on values worked out by hand: target / argmax
cells on square and non-square maps (row-major ties, clipping, rounding), cell accuracy within 0 and 1
cells, peak and true-cell probabilities of softmaxes of small integers (one map at logits near 200,
where only a shifted softmax stays finite), the argmax read-out's error beside the soft-argmax one, the
rotation split half a degree inside and outside the 15 degree balls around the truth and its 90 / 180
degree turns (and exactly on the bound), the trivial predictors and the split bounds, with the has_pose
/ has_rotation flags, groups, batching and reset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gageo.metrics import GeoLocMetrics
from gageo.metrics.camera_diagnostics import (
    BOUND_NAMES,
    CONFUSION_TOLERANCE_DEG,
    argmax_cells,
    heatmap_diagnostics,
    rotation_split,
    split_bounds,
    target_cells,
    trivial_errors,
    turned_about_vertical,
)
from gageo.metrics.functional import rotation_error_deg
from gageo.metrics.geoloc import DIAGNOSTICS
from gageo.metrics.pose_bounds import pose_bounds

S = 100
C30, S30 = math.sqrt(3.0) / 2.0, 0.5


def upright(heading_deg: float) -> np.ndarray:
    """``Rz(h)·Rx(90)`` = [[c, 0, s], [s, 0, -c], [0, 1, 0]]: trace cos h, so its angle to the identity is
    acos((cos h - 1) / 2) (90 deg at h = 0, 120 at +-90)."""
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    return np.array([[c, 0.0, s], [s, 0.0, -c], [0.0, 1.0, 0.0]], np.float32)


# ------------------------------------------------------------------------------------------ cells
def test_target_cells_round_and_clip_on_the_grid():
    # grid 5: points 0, 1/4, ..., 1. x 0.37 -> round(1.48) = 1, y 0.13 -> round(0.52) = 1;
    # (1.3, -0.4) -> clipped (1, 0) -> col 4, row 0; (0.1, 0.9) -> col round(0.4) = 0, row round(3.6) = 4
    row, col = target_cells([[0.37, 0.13], [1.3, -0.4], [0.1, 0.9]], 5)
    assert col.tolist() == [1, 4, 0] and row.tolist() == [1, 0, 4]
    assert row.dtype == col.dtype == np.int64
    flat_row, flat_col = target_cells(np.array([0.37, 0.13, 1.3, -0.4]), 5)  # flat (x, y) pairs
    assert flat_col.tolist() == [1, 4] and flat_row.tolist() == [1, 0]


def test_argmax_cells_are_row_major_on_a_non_square_map():
    maps = np.zeros((3, 2, 3), np.float32)
    maps[0, 1, 2] = 5.0  # flat 5 -> (1, 2)
    maps[1] = [[0.0, 5.0, 5.0], [5.0, 0.0, 0.0]]  # a tie: the first in row-major order, flat 1 -> (0, 1)
    maps[2, 1, 0] = 1.0  # flat 3 -> (1, 0)
    row, col = argmax_cells(maps)
    assert row.tolist() == [1, 0, 1] and col.tolist() == [2, 1, 0]


# ------------------------------------------------------------------------------------------ heatmap
def four_maps() -> tuple[np.ndarray, np.ndarray]:
    """3 x 3 maps (grid 0, 0.5, 1), GT (x, y), float32:

    A: log 6 at (2, 0), zeros elsewhere: softmax 6/14 there, 1/14 elsewhere; GT (0.1, 0.9) -> cell (2, 0):
       a hit; argmax at (x 0, y 1): error hypot(0.1, 0.1) * 100.
    B: log 8 at (0, 2): 8/16; GT (0.6, 0.7) -> cell (1, 1), one row and one column off (within one),
       true cell 1/16; argmax (1, 0): error hypot(0.4, 0.7) * 100.
    C: log 4 at (1, 0): 4/12; GT (0.95, 0.45) -> cell (1, 2), two columns off, true cell 1/12; argmax
       (0, 0.5): error hypot(0.95, 0.05) * 100.
    D: every logit 200, 200 + log 2 at (2, 1): 2/10 (exp(200) overflows float32: only the shifted softmax
       is finite); GT (1.3, -0.2) -> clipped (1, 0) -> cell (0, 2), two rows and one column off, true cell
       1/10; argmax (0.5, 1): error hypot(0.5, 1.0) * 100 against the clipped GT.
    """
    maps = np.zeros((4, 3, 3), np.float32)
    maps[0, 2, 0] = math.log(6.0)
    maps[1, 0, 2] = math.log(8.0)
    maps[2, 1, 0] = math.log(4.0)
    maps[3] = 200.0
    maps[3, 2, 1] = 200.0 + math.log(2.0)
    gt = np.array([[0.1, 0.9], [0.6, 0.7], [0.95, 0.45], [1.3, -0.2]], np.float32)
    return maps, gt


PEAK = [6 / 14, 8 / 16, 4 / 12, 2 / 10]
TRUE_CELL = [6 / 14, 1 / 16, 1 / 12, 1 / 10]
ARGMAX_ERR = [math.hypot(0.1, 0.1) * S, math.hypot(0.4, 0.7) * S, math.hypot(0.95, 0.05) * S, math.hypot(0.5, 1.0) * S]


def test_heatmap_diagnostics_by_hand():
    maps, gt = four_maps()
    out = heatmap_diagnostics(maps, gt, S)
    assert set(out) == {"cell_acc", "cell_acc1", "peak_prob", "true_cell_prob", "pos_err_argmax"}
    assert out["cell_acc"].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert out["cell_acc1"].tolist() == [1.0, 1.0, 0.0, 0.0]
    assert out["peak_prob"] == pytest.approx(PEAK, rel=2e-5)
    assert out["true_cell_prob"] == pytest.approx(TRUE_CELL, rel=2e-5)
    assert out["pos_err_argmax"] == pytest.approx(ARGMAX_ERR, rel=1e-6)
    assert all(v.dtype == np.float64 and v.shape == (4,) for v in out.values())
    # float64 logits and a flat position list give the same; image_size is read as an int
    again = heatmap_diagnostics(maps.astype(np.float64), gt.reshape(-1).tolist(), 100.0)
    assert {k: v.tolist() for k, v in again.items()} == {k: v.tolist() for k, v in out.items()}


def test_heatmap_diagnostics_refuse_bad_shapes_by_name():
    with pytest.raises(ValueError) as info:
        heatmap_diagnostics(np.zeros((2, 3, 4), np.float32), np.zeros((2, 2)), S)
    assert str(info.value) == "heatmap_logits must be [N,P,P]; got (2, 3, 4)"
    with pytest.raises(ValueError) as info:
        heatmap_diagnostics(np.zeros((3, 3), np.float32), np.zeros((3, 2)), S)
    assert str(info.value) == "heatmap_logits must be [N,P,P]; got (3, 3)"
    with pytest.raises(ValueError) as info:
        heatmap_diagnostics(np.zeros((3, 3, 3), np.float32), np.zeros((2, 2)), S)
    assert str(info.value) == "heatmap_diagnostics: 3 maps but 2 positions"


# ------------------------------------------------------------------------------------------ rotation
def test_turned_about_vertical_by_hand():
    np.testing.assert_allclose(turned_about_vertical(np.eye(3), 90.0),
                               [[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]], atol=1e-7)
    # Rz(30)·Rx(90) = [[c, 0, s], [s, 0, -c], [0, 1, 0]]
    turned = turned_about_vertical(upright(0.0)[None], 30.0)
    assert turned.dtype == np.float32 and turned.shape == (1, 3, 3)
    np.testing.assert_allclose(turned[0], [[C30, 0.0, S30], [S30, 0.0, -C30], [0.0, 1.0, 0.0]], atol=1e-7)
    np.testing.assert_allclose(turned_about_vertical(upright(0.0), -30.0)[0],
                               [[C30, 0.0, -S30], [-S30, 0.0, -C30], [0.0, 1.0, 0.0]], atol=1e-7)


# turn about the vertical (deg) -> (within 15 of the truth, of a 90 deg turn, of the 180 deg turn): half a
# degree inside / outside each ball, on both sides of each centre (the geodesic angle between Rz(a)·R and
# Rz(b)·R is |a - b| wrapped to [0, 180])
TURNS = {
    14.5: (1, 0, 0), -14.5: (1, 0, 0), 15.5: (0, 0, 0), -15.5: (0, 0, 0),
    75.5: (0, 1, 0), 104.5: (0, 1, 0), -75.5: (0, 1, 0), -104.5: (0, 1, 0), 74.5: (0, 0, 0), -105.5: (0, 0, 0),
    165.5: (0, 0, 1), -165.5: (0, 0, 1), 180.0: (0, 0, 1), 164.5: (0, 0, 0), -164.5: (0, 0, 0), 45.0: (0, 0, 0),
}


def test_rotation_split_inside_and_outside_each_ball():
    assert CONFUSION_TOLERANCE_DEG == 15.0
    turns = list(TURNS)
    gt = np.stack([upright(h) for h in np.linspace(-170.0, 170.0, len(turns))])
    pred = np.concatenate([turned_about_vertical(g[None], t) for g, t in zip(gt, turns)])
    out = rotation_split(pred, gt)
    assert set(out) == {"rot_within15", "rot_near90", "rot_near180"}
    got = list(zip(out["rot_within15"].tolist(), out["rot_near90"].tolist(), out["rot_near180"].tolist()))
    assert dict(zip(turns, got)) == TURNS
    assert all(v.dtype == np.float64 for v in out.values())
    # a wider tolerance takes in the 15.5 / 74.5 / 164.5 turns
    wide = rotation_split(pred, gt, tolerance_deg=16.0)
    assert wide["rot_within15"][turns.index(15.5)] == 1 and wide["rot_near90"][turns.index(74.5)] == 1
    assert wide["rot_near180"][turns.index(164.5)] == 1 and wide["rot_near180"][turns.index(-164.5)] == 1


def test_rotation_split_counts_an_error_equal_to_the_tolerance_as_near():
    gt = upright(20.0)[None]
    pred = turned_about_vertical(gt, 10.0)
    error = float(rotation_error_deg(pred, gt)[0])
    assert error == pytest.approx(10.0, abs=1e-3)
    assert rotation_split(pred, gt, tolerance_deg=error)["rot_within15"].tolist() == [1.0]
    assert rotation_split(pred, gt, tolerance_deg=np.nextafter(error, 0.0))["rot_within15"].tolist() == [0.0]
    for centre, key in ((90.0, "rot_near90"), (-90.0, "rot_near90"), (180.0, "rot_near180")):
        near = turned_about_vertical(gt, centre + 10.0)
        err = float(rotation_error_deg(near, turned_about_vertical(gt, centre))[0])
        assert rotation_split(near, gt, tolerance_deg=err)[key].tolist() == [1.0], centre
        assert rotation_split(near, gt, tolerance_deg=np.nextafter(err, 0.0))[key].tolist() == [0.0], centre


# ------------------------------------------------------------------------------------------ trivial, bounds
def test_trivial_errors_by_hand():
    out = trivial_errors([[0.8, 0.1], [1.5, 0.5]], [upright(0.0), upright(90.0)], 100.0)
    assert out["pos_err_centre"] == pytest.approx([50.0, 50.0], rel=1e-6)  # hypot(0.3, 0.4); (1, 0.5) clipped
    assert out["rot_err_identity"] == pytest.approx([90.0, 120.0], abs=1e-3)
    assert set(trivial_errors([[0.8, 0.1]], None, S)) == {"pos_err_centre"}
    assert set(trivial_errors(None, [upright(0.0)], S)) == {"rot_err_identity"}
    assert trivial_errors(None, None, S) == {}


def bound_inputs():
    cam = np.array([[0.2, 0.3], [0.7, 0.9], [0.5, 0.1]], np.float32)
    box = np.array([[0.25, 0.4, 0.1, 0.2], [0.6, 0.7, 0.2, 0.2], [0.5, 0.3, 0.4, 0.1]])
    rot = np.stack([upright(10.0), upright(100.0), upright(-60.0)])
    return cam, box, rot


def test_split_bounds_are_pose_bounds_under_the_reported_names():
    cam, box, rot = bound_inputs()
    ref = pose_bounds(cam, box, rot, S)
    got = split_bounds(cam, box, rot, 100.0)
    assert BOUND_NAMES == {"rot_best_constant": "rot_err_best_constant", "rot_given_heading": "rot_err_given_heading",
                           "pos_given_target": "pos_err_given_target",
                           "pos_given_target_heading": "pos_err_given_target_heading"}
    assert got == {name: float(ref[key]) for key, name in BOUND_NAMES.items()}
    assert all(type(v) is float for v in got.values())
    empty = split_bounds(np.zeros((0, 2)), np.zeros((0, 4)), np.zeros((0, 3, 3)), S)
    assert set(empty) == set(BOUND_NAMES.values()) and all(math.isnan(v) for v in empty.values())


# ------------------------------------------------------------------------------------------ GeoLocMetrics
HEADINGS = [0.0, 90.0, -90.0, 60.0]  # identity errors 90, 120, 120, acos(-1/4)
PRED_TURNS = [14.5, 75.5, 165.5, -75.5]  # A within, B near 90, C near 180, D near 90
BOXES = [[0.5, 0.4, 0.2, 0.2], [0.3, 0.3, 0.2, 0.2], [0.6, 0.7, 0.2, 0.2], [0.5, 0.5, 0.2, 0.4]]


def camera_case(flags: bool = True):
    """The four maps of ``four_maps``; has_pose False for D, has_rotation False for B (when ``flags``)."""
    maps, gt = four_maps()
    rot = np.stack([upright(h) for h in HEADINGS])
    pred_rot = np.concatenate([turned_about_vertical(r[None], t) for r, t in zip(rot, PRED_TURNS)])
    boxes = torch.tensor(BOXES)
    outputs = {"pred_boxes": boxes[:, None], "mask_logits": torch.full((4, 1, S, S), -10.0),
               "heatmap_logits": torch.from_numpy(maps), "rotation_matrix": torch.from_numpy(pred_rot),
               "position": torch.tensor([[0.5, 0.5]] * 4)}
    batch = {"target_box": boxes, "target_mask": torch.zeros(4, 1, S, S), "camera_position": torch.from_numpy(gt),
             "rotation": torch.from_numpy(rot), "meta": {"task_type": ["drone", "ground", "drone", "ground"]}}
    if flags:
        batch["has_pose"] = torch.tensor([True, True, True, False])
        batch["has_rotation"] = torch.tensor([True, False, True, True])
    return outputs, batch


def mean(values, keep):
    return sum(v for v, k in zip(values, keep) if k) / sum(keep)


CENTRE_ERR = [math.hypot(0.4, 0.4) * S, math.hypot(0.1, 0.2) * S, math.hypot(0.45, 0.05) * S, math.hypot(0.5, 0.5) * S]
IDENTITY_ERR = [90.0, 120.0, 120.0, math.degrees(math.acos(-0.25))]


def test_geoloc_metrics_accumulate_the_diagnostics_by_hand():
    outputs, batch = camera_case()
    metric = GeoLocMetrics(S, group_keys=("task_type",))
    metric.update(outputs, batch)
    result = metric.compute()
    pose, rot = [1, 1, 1, 0], [1, 0, 1, 1]
    assert result["cell_acc"] == pytest.approx(1 / 3) and result["cell_acc1"] == pytest.approx(2 / 3)
    assert result["peak_prob"] == pytest.approx(mean(PEAK, pose), rel=2e-5)
    assert result["true_cell_prob"] == pytest.approx(mean(TRUE_CELL, pose), rel=2e-5)
    assert result["pos_err_argmax"] == pytest.approx(mean(ARGMAX_ERR, pose), rel=1e-6)
    # the soft-argmax read-out at the tile centre: its error is the centre's
    assert result["pos_err"] == pytest.approx(mean(CENTRE_ERR, pose), rel=1e-6)
    assert result["pos_err_centre"] == pytest.approx(mean(CENTRE_ERR, pose), rel=1e-6)
    assert result["rot_within15"] == pytest.approx(1 / 3) and result["rot_near90"] == pytest.approx(1 / 3)
    assert result["rot_near180"] == pytest.approx(1 / 3)
    assert result["rot_err_identity"] == pytest.approx(mean(IDENTITY_ERR, rot), abs=1e-3)
    # groups: drone = A, C (both flags); ground = B (pose only), D (rotation only)
    assert result["task/drone/cell_acc"] == 0.5 and result["task/drone/cell_acc1"] == 0.5
    assert result["task/ground/cell_acc"] == 0.0 and result["task/ground/cell_acc1"] == 1.0
    assert result["task/ground/peak_prob"] == pytest.approx(0.5, rel=1e-6)
    assert result["task/drone/rot_within15"] == 0.5 and result["task/drone/rot_near180"] == 0.5
    assert result["task/ground/rot_near90"] == 1.0 and result["task/ground/rot_within15"] == 0.0
    assert result["task/ground/pos_err_centre"] == pytest.approx(CENTRE_ERR[1], rel=1e-6)
    assert result["task/ground/rot_err_identity"] == pytest.approx(IDENTITY_ERR[3], abs=1e-3)
    # the split bounds: pose_bounds on the samples with both flags (A, C), from their box centres
    ref = pose_bounds(batch["camera_position"][[0, 2]].numpy(), np.array(BOXES)[[0, 2]], batch["rotation"][[0, 2]].numpy(), S)
    for key, name in BOUND_NAMES.items():
        assert result[name] == pytest.approx(ref[key], rel=1e-5, abs=1e-4), name
        assert f"task/drone/{name}" not in result
    assert set(DIAGNOSTICS) <= set(result) and all(f"task/drone/{k}" in result for k in DIAGNOSTICS)

    # two batches give the same; reset forgets the kept samples
    split = GeoLocMetrics(S, group_keys=("task_type",))
    for part in (slice(0, 1), slice(1, 4)):
        split.update({k: v[part] for k, v in outputs.items()},
                     {k: ({m: x[part] for m, x in v.items()} if k == "meta" else v[part]) for k, v in batch.items()})
    assert split.compute() == pytest.approx(result, nan_ok=True)
    split.reset()
    with pytest.warns(UserWarning, match="called before the ``update``"):  # torchmetrics' note: nothing added
        empty = split.compute()
    assert all(math.isnan(empty[name]) for name in BOUND_NAMES.values())


def test_without_flags_every_sample_counts():
    outputs, batch = camera_case(flags=False)
    metric = GeoLocMetrics(S, group_keys=())
    metric.update(outputs, batch)
    result = metric.compute()
    assert result["cell_acc"] == 0.25 and result["cell_acc1"] == 0.5
    assert result["peak_prob"] == pytest.approx(sum(PEAK) / 4, rel=2e-5)
    assert result["pos_err_argmax"] == pytest.approx(sum(ARGMAX_ERR) / 4, rel=1e-6)
    assert (result["rot_within15"], result["rot_near90"], result["rot_near180"]) == (0.25, 0.5, 0.25)
    assert result["pos_err_centre"] == pytest.approx(sum(CENTRE_ERR) / 4, rel=1e-6)
    assert result["rot_err_identity"] == pytest.approx(sum(IDENTITY_ERR) / 4, abs=1e-3)
    ref = pose_bounds(batch["camera_position"].numpy(), np.array(BOXES), batch["rotation"].numpy(), S)
    assert result["pos_err_given_target"] == pytest.approx(ref["pos_given_target"], rel=1e-5)
    assert result["rot_err_given_heading"] == pytest.approx(ref["rot_given_heading"], rel=1e-5, abs=1e-4)


def test_missing_inputs_leave_their_diagnostics_nan():
    outputs, batch = camera_case()
    plain = {k: outputs[k] for k in ("pred_boxes", "mask_logits")}
    metric = GeoLocMetrics(S, group_keys=())
    metric.update(plain, batch)  # no heatmap, no rotation: the trivial predictors and the bounds stay
    result = metric.compute()
    for name in ("cell_acc", "cell_acc1", "peak_prob", "true_cell_prob", "pos_err_argmax", "rot_within15",
                 "rot_near90", "rot_near180"):
        assert math.isnan(result[name]), name
    assert result["pos_err_centre"] == pytest.approx(mean(CENTRE_ERR, [1, 1, 1, 0]), rel=1e-6)
    assert result["rot_err_identity"] == pytest.approx(mean(IDENTITY_ERR, [1, 0, 1, 1]), abs=1e-3)
    assert math.isfinite(result["rot_err_best_constant"])
    # no pose ground truth at all: every diagnostic and bound is NaN
    bare = GeoLocMetrics(S, group_keys=())
    bare.update(outputs, {k: batch[k] for k in ("target_box", "target_mask")})
    out = bare.compute()
    assert all(math.isnan(out[name]) for name in [*DIAGNOSTICS, *BOUND_NAMES.values()])
    # ground truth, but no sample flagged: NaN as well
    none = GeoLocMetrics(S, group_keys=())
    none.update(outputs, {**batch, "has_pose": torch.zeros(4, dtype=torch.bool),
                          "has_rotation": torch.zeros(4, dtype=torch.bool)})
    out = none.compute()
    assert all(math.isnan(out[name]) for name in [*DIAGNOSTICS, *BOUND_NAMES.values()])
    assert out["count"] == 4


def test_camera_diagnostics_off_reports_the_official_names_only():
    outputs, batch = camera_case()
    on, off = GeoLocMetrics(S, group_keys=()), GeoLocMetrics(S, group_keys=(), camera_diagnostics=False)
    on.update(outputs, batch)
    off.update(outputs, batch)
    with_diag, without = on.compute(), off.compute()
    assert set(with_diag) - set(without) == {*DIAGNOSTICS, *BOUND_NAMES.values()}
    assert {k: with_diag[k] for k in without} == pytest.approx(without, nan_ok=True)
    assert not hasattr(off, "bound_samples") and off.sums.shape[1] == len(off.sum_fields) < on.sums.shape[1]
