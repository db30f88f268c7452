"""Hand-computed oracles for the oracle pose bounds (``gageo.metrics.pose_bounds``), fast enough for mutation
testing (issue 32).

Cameras and target centres are dyadic fractions of a 64-px tile and the rotations are exact quarter turns,
so every bound is a closed form: headings 0 and 90 deg at pitch 90 deg (optical axes +x and +y), cameras
0.1875 / 0.25 tiles off their targets; the best single rotation is 45 deg from both; the mean offset in each
sample's heading frame puts both cameras 6 px off. ``tests/test_pose_bounds.py`` has the property tests and
the script's agreement with ``GeoLocMetrics``.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from gageo.metrics.pose_bounds import (
    _pitch_of,
    _turn,
    centre_position_errors,
    heading_of,
    identity_rotation_errors,
    pose_bounds,
    rotation_from_heading_pitch,
)


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (plain Python)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


ROT_FLOOR = math.degrees(math.acos(1 - 1e-7))  # identical rotations: the official clip at 1 - 1e-7
# Rz(heading) Ry(90 deg): the optical axis (third column) is (cos h, sin h, 0)
LOOK_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])   # heading 0
LOOK_Y = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])  # heading 90 deg


def test_centre_position_errors_clip_the_camera_first():
    """(3/16, 4/16) from the centre is 5/16 of 64 px = 20; (1.5, 0.5) is clipped to (1, 0.5): 32;
    (-1, 0.5) to (0, 0.5): 32; on the centre: 0."""
    cams = np.array([[0.6875, 0.75], [1.5, 0.5], [-1.0, 0.5], [0.5, 0.5]])
    errors = centre_position_errors(cams, 64)
    assert errors.tolist() == [20.0, 32.0, 32.0, 0.0] and errors.dtype == np.float64
    assert centre_position_errors(cams.reshape(-1), 64.0).tolist() == [20.0, 32.0, 32.0, 0.0]


def test_identity_rotation_errors_by_hand():
    """trace LOOK_X = 1: 90 deg; trace LOOK_Y = 0: acos(-1/2) = 120 deg; the identity: the clip floor."""
    errors = identity_rotation_errors(np.stack([LOOK_X, LOOK_Y, np.eye(3)]))
    assert errors.tolist() == [pytest.approx(90.0, abs=1e-9), pytest.approx(120.0, abs=1e-5),
                               pytest.approx(ROT_FLOOR, abs=1e-12)]
    assert identity_rotation_errors(LOOK_Y.reshape(9)).tolist() == [pytest.approx(120.0, abs=1e-5)]


def test_heading_and_pitch_of_the_optical_axis():
    """The optical axis is the third column: (1, 0, 0) heading 0, pitch 90; (0, 1, 0) heading 90; (-1, 0, 0)
    heading 180; (1, 1, 0) / sqrt 2 heading 45; the identity looks along +z: pitch 0; (0, -1, -1) / sqrt 2:
    heading -90, pitch 135."""
    r = math.sqrt(0.5)
    columns = [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (r, r, 0), (0, 0, 1), (0, -r, -r)]
    rot = np.zeros((len(columns), 3, 3))
    rot[:, :, 2] = columns
    rot[:, 0, 0] = 5.0  # the other columns do not matter
    assert np.degrees(heading_of(rot))[[0, 1, 2, 3, 5]].tolist() == pytest.approx([0, 90, 180, 45, -90], abs=1e-12)
    assert np.degrees(_pitch_of(rot)).tolist() == pytest.approx([90, 90, 90, 90, 0, 135], abs=1e-12)
    assert heading_of(rot.reshape(-1, 9).astype(np.float32))[1] == pytest.approx(math.pi / 2, abs=1e-12)


def test_rotation_from_heading_pitch_by_hand():
    """Rz(h) Ry(p): heading 0 / 90 deg at pitch 90 deg are LOOK_X / LOOK_Y; a general one is the product of
    the two elementary matrices, in float32."""
    rot = rotation_from_heading_pitch(np.array([0.0, math.pi / 2]), math.pi / 2)
    assert rot.dtype == np.float32 and rot.shape == (2, 3, 3)
    np.testing.assert_allclose(rot, np.stack([LOOK_X, LOOK_Y]), atol=1e-7)
    h, p = 0.3, 1.2
    rz = np.array([[math.cos(h), -math.sin(h), 0], [math.sin(h), math.cos(h), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    np.testing.assert_allclose(rotation_from_heading_pitch(h, p)[0], rz @ ry, atol=1e-7)


def test_turn_rotates_counter_clockwise():
    vectors = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]])
    np.testing.assert_allclose(_turn(vectors, np.full(3, math.pi / 2)), [[0, 1], [-2, 0], [-4, 3]], atol=1e-12)
    np.testing.assert_allclose(_turn(vectors, np.array([0.0, math.pi, -math.pi / 2])), [[1, 0], [0, -2], [4, -3]],
                               atol=1e-12)


def test_pose_bounds_of_two_samples_by_hand():
    """Sample 0: heading 0, target (0.5, 0.5), camera (0.6875, 0.75); sample 1: heading 90 deg, target
    (0.25, 0.5), camera (0.5, 0.5). S = 64.

    * rotation: identity 90 and 120 deg; one rotation for both: Rz(g) Ry(90) is |g - h| from each, at best
      45 deg (any grid heading strictly between 0 and 90 deg); the true headings: the clip floor.
    * tile centre: 20 and 0 px.
    * target + mean offset (0.21875, 0.125): each camera (1/32, 1/8) tiles off: 2 sqrt 17 px.
    * target + the mean offset in the heading frame: turned by -h, the offsets are (0.1875, 0.25) and
      (0, -0.25) (mean (0.09375, 0): 2 sqrt 73 px off each) or, the other way round, (0.1875, 0.25) and
      (0, 0.25) (mean (0.09375, 0.25): 6 px off each); the better, 6 px, is kept, with that offset's length
      |(0.09375, 0.25)| S = 2 sqrt 73.
    """
    cams = np.array([[0.6875, 0.75], [0.5, 0.5]])
    boxes = np.array([[0.5, 0.5, 0.2, 0.1], [0.25, 0.5, 0.3, 0.3]])
    out = pose_bounds(cams, boxes, np.stack([LOOK_X, LOOK_Y]), 64)
    assert out["count"] == 2.0
    assert out["rot_identity"] == pytest.approx(105.0, abs=1e-5)
    assert out["rot_best_constant"] == pytest.approx(45.0, abs=1e-3)
    assert out["rot_given_heading"] == pytest.approx(ROT_FLOOR, abs=1e-6)
    assert out["pos_tile_centre"] == 10.0
    assert out["pos_given_target"] == pytest.approx(2 * math.sqrt(17), rel=1e-6)
    assert out["pos_given_target_heading"] == pytest.approx(6.0, rel=1e-6)
    assert out["offset_px"] == pytest.approx(2 * math.sqrt(73), rel=1e-9)
    assert set(out) == {"count", "rot_identity", "rot_best_constant", "rot_given_heading", "pos_tile_centre",
                        "pos_given_target", "pos_given_target_heading", "offset_px"}
    # a coarse grid of 4 headings (-180, -90, 0, 90 deg): the best single rotation is 0 or 90 deg, the
    # mean of the floor and 90
    coarse = pose_bounds(cams, boxes, np.stack([LOOK_X, LOOK_Y]), 64, yaw_steps=4)
    assert coarse["rot_best_constant"] == pytest.approx((ROT_FLOOR + 90.0) / 2, abs=1e-4)


def test_best_constant_rotation_uses_a_72_step_grid():
    """One sample with heading 2.5 deg: the 5-deg grid (-180 + 5 k, endpoint excluded) is 2.5 deg off at best;
    73 steps or an included endpoint would put a grid heading within 0.04 deg of it."""
    rot = rotation_from_heading_pitch(np.array([math.radians(2.5)]), math.pi / 2)
    out = pose_bounds(np.array([[0.5, 0.5]]), np.array([[0.5, 0.5, 0.1, 0.1]]), rot, 64)
    assert out["rot_best_constant"] == pytest.approx(2.5, abs=1e-3)
    assert out["rot_given_heading"] == pytest.approx(ROT_FLOOR, abs=1e-6)


def test_predicted_and_ground_truth_cameras_are_clipped_to_the_tile():
    """Heading 0 for both (the heading frame is the image frame). Camera A (1.25, 0.5) is clipped to (1, 0.5):
    offsets (0.125, 0) from target (0.875, 0.5) and (0.25, 0) for B (target (0.5, 0.5), camera (0.75, 0.5));
    the mean 0.1875 puts A's prediction at 1.0625, clipped to 1 (0 px off), B's 0.0625 tiles (4 px) off."""
    cams = np.array([[1.25, 0.5], [0.75, 0.5]])
    boxes = np.array([[0.875, 0.5, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1]])
    out = pose_bounds(cams, boxes, np.stack([LOOK_X, LOOK_X]), 64)
    assert out["pos_given_target"] == pytest.approx(2.0, rel=1e-6)
    assert out["pos_given_target_heading"] == pytest.approx(2.0, rel=1e-6)
    assert out["offset_px"] == pytest.approx(0.1875 * 64, rel=1e-9)
    assert out["pos_tile_centre"] == pytest.approx((32.0 + 16.0) / 2, rel=1e-9)


def test_pose_bounds_needs_samples():
    with pytest.raises(ValueError, match="N > 0 samples of each; got 0 cameras, 0 boxes, 0 rotations"):
        pose_bounds(np.zeros((0, 2)), np.zeros((0, 4)), np.zeros((0, 3, 3)), 64)
    with pytest.raises(ValueError, match="got 2 cameras, 2 boxes, 1 rotations"):
        pose_bounds(np.zeros((2, 2)), np.zeros((2, 4)), np.zeros((1, 3, 3)), 64)


def test_cameras_and_predictions_are_clipped_at_the_left_edge_too():
    """Heading 0 for both. Camera A (-0.25, 0.5) is clipped to (0, 0.5): offsets (-0.125, 0) from target
    (0.125, 0.5) and (-0.25, 0) for B (target (0.5, 0.5), camera (0.25, 0.5)); the mean -0.1875 puts A's
    prediction at -0.0625, clipped to 0 (0 px off), B's 0.0625 tiles (4 px) off."""
    cams = np.array([[-0.25, 0.5], [0.25, 0.5]])
    boxes = np.array([[0.125, 0.5, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1]])
    out = pose_bounds(cams, boxes, np.stack([LOOK_X, LOOK_X]), 64)
    assert out["pos_given_target"] == pytest.approx(2.0, rel=1e-6)
    assert out["pos_given_target_heading"] == pytest.approx(2.0, rel=1e-6)
    assert out["offset_px"] == pytest.approx(0.1875 * 64, rel=1e-9)
    assert out["pos_tile_centre"] == pytest.approx((32.0 + 16.0) / 2, rel=1e-9)


def test_the_better_turn_sign_is_kept_either_way():
    """Camera 1 (heading 90 deg) sits at (-0.25, 0.1875) from its target: turned by -90 deg that is (0.1875,
    0.25), camera 0's offset (heading 0). The + sign fits both exactly (0 px, offset 0.3125 S = 20 px); the -
    sign's offsets cancel (offset 0, each camera 20 px off). The hand case of
    ``test_pose_bounds_of_two_samples_by_hand`` keeps the - sign."""
    cams = np.array([[0.6875, 0.75], [0.25, 0.6875]])
    boxes = np.array([[0.5, 0.5, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1]])
    out = pose_bounds(cams, boxes, np.stack([LOOK_X, LOOK_Y]), 64)
    assert out["pos_given_target_heading"] == pytest.approx(0.0, abs=1e-5)
    assert out["offset_px"] == pytest.approx(20.0, rel=1e-9)


def test_cameras_are_read_in_float32_and_boxes_in_float64():
    """Heading 0, one sample: the offset is exactly camera - target, so offset_px = |camera - target| S with
    the camera rounded to float32 and the target kept in float64 (also when given as float32: the
    difference of two float32 values, 0.3 - 0.1, is not a float32)."""
    look = LOOK_X[None]
    out = pose_bounds([[0.1, 0.5]], [[0.3, 0.5, 0.1, 0.1]], look, 64)
    assert out["offset_px"] == pytest.approx((0.3 - f32(0.1)) * 64, rel=1e-13)
    assert out["offset_px"] != pytest.approx(0.2 * 64, rel=1e-10)
    out = pose_bounds(np.float32([[0.1, 0.5]]), np.float32([[0.3, 0.5, 0.1, 0.1]]), look.astype(np.float32), 64)
    assert out["offset_px"] == pytest.approx((f32(0.3) - f32(0.1)) * 64, rel=1e-13)
    assert out["offset_px"] != pytest.approx(float(np.float32(0.3) - np.float32(0.1)) * 64, rel=1e-10)


def test_headings_come_from_the_float32_rotations():
    """Sample 1 looks along heading 0.3 rad, given in float64: the heading is read from the float32-rounded
    axis (cos 0.3, sin 0.3), which moves it by ~1e-8 rad and the mean offset in the heading frame with it."""
    h = 0.3
    rz = np.array([[math.cos(h), -math.sin(h), 0], [math.sin(h), math.cos(h), 0], [0, 0, 1]])
    look_h = rz @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    heading32 = math.atan2(f32(look_h[1, 2]), f32(look_h[0, 2]))
    assert abs(heading32 - h) > 1e-9
    offsets = [(0.1875, 0.25), (0.125, -0.0625)]
    cams = np.array([[0.6875, 0.75], [0.625, 0.4375]])
    boxes = np.array([[0.5, 0.5, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1]])

    def turn(v, a):
        return (math.cos(a) * v[0] - math.sin(a) * v[1], math.sin(a) * v[0] + math.cos(a) * v[1])

    fits = []
    for sign in (1.0, -1.0):
        locals_ = [turn(offsets[0], -sign * 0.0), turn(offsets[1], -sign * heading32)]
        mean = ((locals_[0][0] + locals_[1][0]) / 2, (locals_[0][1] + locals_[1][1]) / 2)
        error = sum(math.dist(mean, local) for local in locals_) / 2  # turning back keeps distances
        fits.append((error, math.hypot(*mean) * 64))
    expected = min(fits)
    assert abs(fits[0][0] - fits[1][0]) > 0.01  # no near tie
    out = pose_bounds(cams, boxes, np.stack([LOOK_X, look_h]), 64)
    assert out["offset_px"] == pytest.approx(expected[1], rel=1e-12)
    assert out["pos_given_target_heading"] == pytest.approx(expected[0] * 64, rel=1e-5)


def test_rotation_from_heading_pitch_evaluates_float32_headings_in_float64():
    """A float32 heading is widened before cos / sin (numpy's float32 sin and cos may differ from the
    rounded float64 values, as for 0.5496685 on some builds)."""
    heading = np.float32([0.5496685])
    rot = rotation_from_heading_pitch(heading, math.pi / 2)
    value = float(heading[0])
    assert rot[0, 0, 1] == -f32(math.sin(value)) and rot[0, 1, 1] == f32(math.cos(value))
