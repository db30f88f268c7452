"""Camera diagnostics per sample: what the position heatmap knows beyond its soft-argmax, and how the
rotation errs.

The official metrics score the camera by the soft-argmax position and the rotation's geodesic error; a
map with its peak in the right cell but mass spread elsewhere scores like a blob at the tile centre, and
a heading off by a building's 90 / 180 degree symmetry scores like any other miss. These values tell
those apart (numpy, float32 inputs, the official per-sample rules of ``gageo.metrics.functional``):

* heatmap (``heatmap_diagnostics``), on the P x P position logit map the criterion supervises and its
  ``linspace(0, 1, P)`` grid: the target cell is the camera's nearest cell (GT clipped to [0, 1], as the
  metrics clip it; the cell the heatmap target forces to 1). ``cell_acc``: the argmax cell is the target
  cell; ``cell_acc1``: within one cell of it (Chebyshev distance <= 1, the 3 x 3 neighbourhood);
  ``peak_prob`` / ``true_cell_prob``: the probability of the argmax cell / of the target cell under the
  map's spatial softmax over its P² cells (calibration: a confident map has a high peak, a right one
  puts it on the true cell); ``pos_err_argmax``: the error (px at S, as ``pos_err``) of the argmax read-out,
  the argmax cell's grid point.
* rotation (``rotation_split``), with ``R_h(t) = Rz(t)·R_gt`` the true rotation turned by t about the
  reference frame's vertical (z; ``gageo.metrics.pose_bounds``: the heading turns by t, pitch and roll
  stay): ``rot_within15``: error to ``R_gt`` <= 15 deg; ``rot_near90``: error to ``R_h(+90)`` or
  ``R_h(-90)`` <= 15 deg; ``rot_near180``: error to ``R_h(180)`` <= 15 deg. The three balls are disjoint
  (their centres are 90 deg or more apart), so the three shares and the rest add up to one.
* the trivial predictors per sample: ``pos_err_centre`` (camera at the tile centre) and
  ``rot_err_identity`` (identity rotation); the split-level oracle bounds are ``split_bounds``.
"""

from __future__ import annotations

import numpy as np

from gageo.metrics.functional import position_error_px, rotation_error_deg
from gageo.metrics.pose_bounds import centre_position_errors, identity_rotation_errors, pose_bounds

__all__ = ["BOUND_NAMES", "CONFUSION_TOLERANCE_DEG", "argmax_cells", "heatmap_diagnostics", "rotation_split",
           "split_bounds", "target_cells", "trivial_errors", "turned_about_vertical"]

# "near" a rotation: within this geodesic angle of it (degrees)
CONFUSION_TOLERANCE_DEG = 15.0
# pose_bounds' keys -> the names reported beside the model (the trivial ones are per sample)
BOUND_NAMES: dict[str, str] = {
    "rot_best_constant": "rot_err_best_constant",
    "rot_given_heading": "rot_err_given_heading",
    "pos_given_target": "pos_err_given_target",
    "pos_given_target_heading": "pos_err_given_target_heading",
}


def target_cells(gt_position: np.ndarray, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) [N] of the nearest cell of a ``grid`` x ``grid`` map on ``linspace(0, 1, grid)`` to the GT
    position (normalised x, y, clipped to [0, 1]); float32 as the criterion's heatmap target."""
    pos = np.clip(np.asarray(gt_position, dtype=np.float32).reshape(-1, 2), 0.0, 1.0)
    scale = np.float32(grid - 1)
    col = np.clip(np.round(pos[:, 0] * scale), 0, grid - 1).astype(np.int64)
    row = np.clip(np.round(pos[:, 1] * scale), 0, grid - 1).astype(np.int64)
    return row, col


def argmax_cells(heatmap_logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) [N] of each map's largest logit (the first in row-major order on a tie)."""
    logits = np.asarray(heatmap_logits)
    n, height, width = logits.shape
    flat = logits.reshape(n, height * width).argmax(axis=1)
    return flat // width, flat % width


def heatmap_diagnostics(heatmap_logits: np.ndarray, gt_position: np.ndarray, image_size: int) -> dict[str, np.ndarray]:
    """``cell_acc``, ``cell_acc1`` (0 / 1), ``peak_prob``, ``true_cell_prob`` and ``pos_err_argmax`` (px) [N]
    of position logit maps [N,P,P] (square) against the GT positions [N,2] (see the module docstring)."""
    logits = np.asarray(heatmap_logits, dtype=np.float32)
    if logits.ndim != 3 or logits.shape[1] != logits.shape[2]:
        raise ValueError(f"heatmap_logits must be [N,P,P]; got {logits.shape}")
    n, grid = logits.shape[0], logits.shape[1]
    gt = np.clip(np.asarray(gt_position, dtype=np.float32).reshape(-1, 2), 0.0, 1.0)
    if gt.shape[0] != n:
        raise ValueError(f"heatmap_diagnostics: {n} maps but {gt.shape[0]} positions")
    row, col = target_cells(gt, grid)
    peak_row, peak_col = argmax_cells(logits)
    flat = logits.reshape(n, grid * grid)
    shifted = flat - flat.max(axis=1, keepdims=True)  # a stable softmax in float32
    prob = np.exp(shifted)
    prob /= prob.sum(axis=1, keepdims=True)
    index = np.arange(n)
    axis = np.linspace(0.0, 1.0, grid, dtype=np.float32)
    argmax_position = np.stack([axis[peak_col], axis[peak_row]], axis=1)
    chebyshev = np.maximum(np.abs(peak_row - row), np.abs(peak_col - col))
    return {
        "cell_acc": (chebyshev == 0).astype(np.float64),
        "cell_acc1": (chebyshev <= 1).astype(np.float64),
        "peak_prob": prob[index, peak_row * grid + peak_col].astype(np.float64),
        "true_cell_prob": prob[index, row * grid + col].astype(np.float64),
        "pos_err_argmax": position_error_px(argmax_position, gt, int(image_size)),
    }


def turned_about_vertical(rotation: np.ndarray, degrees: float) -> np.ndarray:
    """``Rz(degrees)·R`` [N,3,3] float32: the rotation with its heading turned, pitch and roll kept."""
    angle = np.radians(degrees)
    c, s = np.cos(angle), np.sin(angle)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (turn @ np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)).astype(np.float32)


def rotation_split(pred_rotation: np.ndarray, gt_rotation: np.ndarray,
                   tolerance_deg: float = CONFUSION_TOLERANCE_DEG) -> dict[str, np.ndarray]:
    """``rot_within15``, ``rot_near90``, ``rot_near180`` (0 / 1) [N]: the prediction within ``tolerance_deg``
    of the truth, of the truth turned by +-90 deg, of the truth turned by 180 deg about the vertical."""
    pred = np.asarray(pred_rotation, dtype=np.float32).reshape(-1, 3, 3)
    gt = np.asarray(gt_rotation, dtype=np.float32).reshape(-1, 3, 3)
    near = lambda target: rotation_error_deg(pred, target) <= tolerance_deg  # noqa: E731
    quarter = near(turned_about_vertical(gt, 90.0)) | near(turned_about_vertical(gt, -90.0))
    return {
        "rot_within15": near(gt).astype(np.float64),
        "rot_near90": quarter.astype(np.float64),
        "rot_near180": near(turned_about_vertical(gt, 180.0)).astype(np.float64),
    }


def trivial_errors(gt_position: np.ndarray | None, gt_rotation: np.ndarray | None,
                   image_size: int) -> dict[str, np.ndarray]:
    """``pos_err_centre`` (px) and ``rot_err_identity`` (deg) [N] of the samples given."""
    out = {}
    if gt_position is not None:
        out["pos_err_centre"] = centre_position_errors(gt_position, int(image_size))
    if gt_rotation is not None:
        out["rot_err_identity"] = identity_rotation_errors(gt_rotation)
    return out


def split_bounds(camera_position: np.ndarray, target_box: np.ndarray, rotation: np.ndarray,
                 image_size: int) -> dict[str, float]:
    """The partly informed oracles of ``pose_bounds`` over a whole split (their offsets and best constant
    are fitted on it), under the names reported beside the model (``BOUND_NAMES``); NaN for no samples."""
    if len(camera_position) == 0:
        return {name: float("nan") for name in BOUND_NAMES.values()}
    bounds = pose_bounds(camera_position, target_box, rotation, int(image_size))
    return {name: float(bounds[key]) for key, name in BOUND_NAMES.items()}
