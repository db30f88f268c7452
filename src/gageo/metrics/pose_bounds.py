"""What the camera outputs need: errors of predictors that are given part of the truth.

A network that has not learned the query's heading in the reference frame can at best predict one
rotation per setup and a camera position from the target alone; these functions say what that scores on
a set of samples, beside what knowing the heading would give. They read only ground truth: camera
positions (normalised, clipped to [0, 1] as the metrics do), target boxes (normalised cxcywh) and
relative rotations ``R = Rz(yaw)·Ry(pitch)·Rx(roll)`` [N,3,3]; errors follow the official per-sample
rules (``gageo.metrics.functional``). The heading is that of the camera's optical axis ``R·(0,0,1)``
on the ground plane, which has no gimbal lock at the street views' pitch of about 90 degrees. Offsets
are fitted on the same samples, so the "given" rows are slightly optimistic bounds, not predictions.
"""

from __future__ import annotations

import math

import numpy as np

from gageo.metrics.functional import position_error_px, rotation_error_deg

__all__ = ["centre_position_errors", "heading_of", "identity_rotation_errors", "pose_bounds",
           "rotation_from_heading_pitch"]


def centre_position_errors(camera_position: np.ndarray, image_size: int) -> np.ndarray:
    """Per-sample error (px) of the camera predicted at the tile centre; GT clipped to [0, 1] [N]."""
    cam = np.clip(np.asarray(camera_position, dtype=np.float32), 0.0, 1.0)  # [N,2] or flat: reshaped there
    return position_error_px(np.full_like(cam, 0.5), cam, int(image_size))


def identity_rotation_errors(rotation: np.ndarray) -> np.ndarray:
    """Per-sample error (degrees) of the identity rotation [N]."""
    rot = np.asarray(rotation, dtype=np.float32).reshape(-1, 3, 3)
    return rotation_error_deg(np.broadcast_to(np.eye(3, dtype=np.float32), rot.shape), rot)


def _optical_axis(rotation: np.ndarray) -> np.ndarray:
    """``R·(0, 0, 1)`` [N,3]: the third column of each rotation, in float64."""
    return np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)[:, :, 2]


def heading_of(rotation: np.ndarray) -> np.ndarray:
    """Heading (radians) of each camera's optical axis on the reference ground plane [N]."""
    axis = _optical_axis(rotation)
    return np.arctan2(axis[:, 1], axis[:, 0])


def _pitch_of(rotation: np.ndarray) -> np.ndarray:
    axis = _optical_axis(rotation)
    return np.arctan2(np.hypot(axis[:, 0], axis[:, 1]), axis[:, 2])  # angle of the axis from +z


def rotation_from_heading_pitch(heading: np.ndarray, pitch: float) -> np.ndarray:
    """``Rz(heading)·Ry(pitch)`` [N,3,3] float32 (roll 0)."""
    heading = np.asarray(heading, dtype=np.float64).reshape(-1)
    c, s, cp, sp = np.cos(heading), np.sin(heading), math.cos(pitch), math.sin(pitch)
    out = np.zeros((heading.size, 3, 3))
    out[:, 0] = np.stack([c * cp, -s, c * sp], 1)
    out[:, 1] = np.stack([s * cp, c, s * sp], 1)
    out[:, 2] = np.stack([np.full_like(c, -sp), np.zeros_like(c), np.full_like(c, cp)], 1)
    return out.astype(np.float32)


def _turn(vectors: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * vectors[:, 0] - s * vectors[:, 1], s * vectors[:, 0] + c * vectors[:, 1]], 1)


def pose_bounds(camera_position: np.ndarray, target_box: np.ndarray, rotation: np.ndarray, image_size: int,
                yaw_steps: int = 72) -> dict[str, float]:
    """Mean errors over N samples of the trivial and the partly informed predictors.

    Rotation (degrees): ``rot_identity``; ``rot_best_constant`` (one rotation for all samples: the
    median pitch and the best heading on a ``yaw_steps`` grid); ``rot_given_heading`` (each sample's true
    heading with the median pitch). Position (pixels at ``image_size``): ``pos_tile_centre``;
    ``pos_given_target`` (the true target centre plus the mean offset from target to camera);
    ``pos_given_target_heading`` (the true target centre plus the mean offset in the frame of each
    sample's heading, turned back: what detection and heading together determine). Also
    ``offset_px``, the length of that mean offset, and ``count``.
    """
    cam = np.clip(np.asarray(camera_position, dtype=np.float32).reshape(-1, 2), 0.0, 1.0)
    box = np.asarray(target_box, dtype=np.float64).reshape(-1, 4)
    rot = np.asarray(rotation, dtype=np.float32).reshape(-1, 3, 3)
    n = cam.shape[0]
    if not (box.shape[0] == rot.shape[0] == n) or n == 0:
        raise ValueError(f"pose_bounds needs N > 0 samples of each; got {n} cameras, {box.shape[0]} boxes, "
                         f"{rot.shape[0]} rotations")
    size = int(image_size)
    heading, pitch = heading_of(rot), float(np.median(_pitch_of(rot)))
    out: dict[str, float] = {"count": float(n)}
    out["rot_identity"] = float(identity_rotation_errors(rot).mean())
    grid = np.linspace(-math.pi, math.pi, yaw_steps, endpoint=False)
    out["rot_best_constant"] = float(min(
        rotation_error_deg(np.repeat(rotation_from_heading_pitch(np.array([h]), pitch), n, 0), rot).mean()
        for h in grid))
    out["rot_given_heading"] = float(rotation_error_deg(rotation_from_heading_pitch(heading, pitch), rot).mean())
    out["pos_tile_centre"] = float(centre_position_errors(cam, size).mean())
    target = box[:, :2]
    offset = cam - target
    out["pos_given_target"] = float(position_error_px(np.clip(target + offset.mean(0), 0, 1), cam, size).mean())
    # the offset in the heading's frame: the sign of the turn depends on the image's axes (y down in
    # pixels, the heading counter-clockwise in the reference frame), so both are fitted and the better kept
    fits = []  # (mean error, offset length) per sign; on a tie the first
    for sign in (1.0, -1.0):
        local = _turn(offset, -sign * heading).mean(0)
        pred = np.clip(target + _turn(np.repeat(local[None], n, 0), sign * heading), 0, 1)
        fits.append((float(position_error_px(pred, cam, size).mean()), float(np.linalg.norm(local) * size)))
    out["pos_given_target_heading"], out["offset_px"] = min(fits, key=lambda fit: fit[0])
    return out
