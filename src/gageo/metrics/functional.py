"""The paper's evaluation metrics per sample, with the official float32 / float64 arithmetic (numpy, CPU).

``per_sample_metrics`` reproduces the official ``evaluate_cmaloc.py`` numbers bit for bit (checked against
``reference/vectors/metrics.*``): the predicted box goes cxcywh -> pixel xyxy in float32, is clipped to
[0, S-1], re-ordered and given a 1-px minimum; the GT xyxy is clipped; the IoU takes float64 corners but
float32 box areas (+1e-16); mAcc (A@0.5:0.95) compares the IoU with float32 thresholds in float32
(numpy >= 2 rules), ACC@0.5 / 0.75 compare in float64; masks are ``prob > 0.5`` and ``gt > 0`` with
IoU = Dice = 1 for two empty masks, AAE = |#pred - #gt| pixels, ME = centroid distance or the image
diagonal when a mask is empty; rotation error = acos(clip((tr(R^T R_gt) - 1) / 2, +-(1 - 1e-7))) in
degrees; position error = ||p - p_gt|| * S in float32. ``summarize_samples`` is the official grouped
summary (plain means over the samples that have a value). ``gageo.metrics.geoloc`` accumulates the same
values in torchmetrics sum states.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence

import numpy as np

from gageo.box_ops import evaluator_box_iou

# np.arange accumulation in float32: 0.5, 0.55000001, 0.60000002, ... (the official thresholds).
DET_THRESHOLDS = np.arange(0.5, 1.0, 0.05, dtype=np.float32)
ROTATION_COS_EPS = 1e-7

# Official group labels (evaluate_cmaloc.GroupedEvaluator.summarize); other labels count only overall.
DEFAULT_GROUP_VALUES: dict[str, tuple[str, ...]] = {
    "task_type": ("drone", "ground"),
    "size_category": ("small", "medium", "large"),
    "shape_category": ("regular", "irregular"),
}
GROUP_PREFIX: dict[str, str] = {"task_type": "task", "size_category": "size", "shape_category": "shape"}


def mask_metrics(pred_mask: np.ndarray, gt_mask: np.ndarray) -> dict[str, np.ndarray]:
    """IoU, Dice, AAE and ME [N] of boolean masks [N,H,W] (official conventions for empty masks)."""
    pred = np.asarray(pred_mask, dtype=bool)
    gt = np.asarray(gt_mask, dtype=bool)
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(f"pred / gt masks must both be [N,H,W]; got {pred.shape} and {gt.shape}")
    _, height, width = pred.shape
    inter = np.logical_and(pred, gt).sum((1, 2))
    union = np.logical_or(pred, gt).sum((1, 2))
    n_pred, n_gt = pred.sum((1, 2)), gt.sum((1, 2))
    total = n_pred + n_gt
    # The counts are int64 (numpy sums booleans in the default integer); their true quotients are float64.
    iou = np.where(union == 0, 1.0, inter / np.maximum(union, 1))
    dice = np.where(total == 0, 1.0, 2.0 * inter / np.maximum(total, 1))
    aae = np.abs(n_pred - n_gt).astype(np.float64)
    cols, rows = np.arange(width), np.arange(height)

    def centroid(mask: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Integer index sums are exact, so sum / count equals numpy's mean of the index arrays.
        safe = np.maximum(count, 1)
        x = (mask.sum(1) @ cols) / safe
        y = (mask.sum(2) @ rows) / safe
        return x, y

    (px, py), (gx, gy) = centroid(pred, n_pred), centroid(gt, n_gt)
    diagonal = float(np.sqrt(height**2 + width**2))
    distance = np.sqrt((px - gx) ** 2 + (py - gy) ** 2)
    me = np.where((n_pred == 0) | (n_gt == 0), diagonal, distance)
    return {"mask_iou": iou, "mask_dice": dice, "mask_aae": aae, "mask_me": me}


def rotation_error_deg(pred_rotation: np.ndarray, gt_rotation: np.ndarray) -> np.ndarray:
    """Official geodesic rotation error in degrees [N] (float32 product and trace, float64 after)."""
    pred = np.asarray(pred_rotation, dtype=np.float32).reshape(-1, 3, 3)
    gt = np.asarray(gt_rotation, dtype=np.float32).reshape(-1, 3, 3)
    out = np.empty(pred.shape[0], dtype=np.float64)
    for i in range(pred.shape[0]):  # one 3x3 product per sample, exactly the official arithmetic
        diff = pred[i].T @ gt[i]
        trace = float(diff[0, 0] + diff[1, 1] + diff[2, 2])
        cos = float(np.clip((trace - 1.0) / 2.0, -1.0 + ROTATION_COS_EPS, 1.0 - ROTATION_COS_EPS))
        out[i] = float(np.degrees(np.arccos(cos)))
    return out


def position_error_px(pred_position: np.ndarray, gt_position: np.ndarray, image_size: int) -> np.ndarray:
    """Official camera-position error ||p - p_gt|| * S [N] (float32 norm and product)."""
    pred = np.asarray(pred_position, dtype=np.float32).reshape(-1, 2)
    gt = np.asarray(gt_position, dtype=np.float32).reshape(-1, 2)
    return np.array([float(np.linalg.norm(pred[i] - gt[i]) * image_size) for i in range(pred.shape[0])],
                    dtype=np.float64)


def per_sample_metrics(
    pred_box_cxcywh: np.ndarray,
    gt_box_xyxy: np.ndarray,
    pred_mask_prob: np.ndarray,
    gt_mask: np.ndarray,
    image_size: int,
    pred_rotation: np.ndarray | None = None,
    gt_rotation: np.ndarray | None = None,
    has_rotation: np.ndarray | None = None,
    pred_position: np.ndarray | None = None,
    gt_position: np.ndarray | None = None,
    has_pose: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Official per-sample values for N samples.

    Inputs: predicted box normalised cxcywh [N,4]; GT box pixel xyxy at ``image_size`` [N,4] (clipped here);
    predicted mask probability [N,S,S] (foreground = > 0.5); GT mask [N,S,S] (foreground = > 0); optional
    rotations [N,3,3], normalised positions [N,2] (the GT already clipped to [0,1]) and their flags [N].
    Returns float64 arrays [N]: ``det_iou``, ``det_hits`` (how many of the 10 mAcc thresholds are met,
    0-10), ``acc50``, ``acc75`` (0/1), ``mask_iou``, ``mask_dice``, ``mask_aae``, ``mask_me``,
    ``rot_err_deg`` and ``pos_err_px`` (NaN where not counted), plus ``pred_box_xyxy`` [N,4] float32.
    """
    iou, pred_xyxy = evaluator_box_iou(pred_box_cxcywh, gt_box_xyxy, image_size)
    num = iou.shape[0]
    # Under numpy >= 2 a float64 value against a float32 threshold compares in float32.
    hits = (iou.astype(np.float32)[:, None] >= DET_THRESHOLDS[None, :]).sum(1).astype(np.float64)
    out: dict[str, np.ndarray] = {
        "pred_box_xyxy": pred_xyxy,
        "det_iou": iou,
        "det_hits": hits,
        "acc50": (iou >= 0.50).astype(np.float64),
        "acc75": (iou >= 0.75).astype(np.float64),
    }
    out.update(mask_metrics(np.asarray(pred_mask_prob) > 0.5, np.asarray(gt_mask) > 0))
    rot = np.full(num, np.nan)
    if pred_rotation is not None and gt_rotation is not None:
        keep = np.ones(num, bool) if has_rotation is None else np.asarray(has_rotation, bool).reshape(-1)
        if keep.any():
            rot[keep] = rotation_error_deg(np.asarray(pred_rotation)[keep], np.asarray(gt_rotation)[keep])
    pos = np.full(num, np.nan)
    if pred_position is not None and gt_position is not None:
        keep = np.ones(num, bool) if has_pose is None else np.asarray(has_pose, bool).reshape(-1)
        if keep.any():
            pos[keep] = position_error_px(np.asarray(pred_position)[keep], np.asarray(gt_position)[keep],
                                          image_size)
    out["rot_err_deg"], out["pos_err_px"] = rot, pos
    return out


def _aggregate(values: Mapping[str, np.ndarray], index: np.ndarray) -> dict[str, float]:
    """Official ``_agg`` on the samples ``index`` (plain numpy means; pose means only where present)."""
    out: dict[str, float] = {
        "count": int(index.size),
        "det_miou": float(np.mean(values["det_iou"][index])),
        "det_avg_acc": float(np.mean(values["det_hits"][index] / len(DET_THRESHOLDS))),
        "det_acc50": float(np.mean(values["acc50"][index])),
        "det_acc75": float(np.mean(values["acc75"][index])),
    }
    for key, name in (("rot_err_deg", "rotation_error_deg"), ("pos_err_px", "pos_err_px")):
        present = values[key][index]
        present = present[~np.isnan(present)]
        if present.size:
            out[name] = float(np.mean(present))
    for key, name in (("mask_iou", "model_miou"), ("mask_dice", "model_mdice"), ("mask_aae", "model_aae"),
                      ("mask_me", "model_me")):
        out[name] = float(np.mean(values[key][index]))
    return out


def summarize_samples(
    values: Mapping[str, np.ndarray],
    groups: Mapping[str, Sequence[str]],
    group_values: Mapping[str, Sequence[str]] = DEFAULT_GROUP_VALUES,
) -> OrderedDict:
    """The official grouped summary of ``per_sample_metrics`` values (official key names and order).

    ``groups`` maps ``task_type`` / ``size_category`` / ``shape_category`` to one label per sample.
    Keys: ``overall``, ``task/*``, ``size/*``, ``shape/*``, then per task ``task×size/*/*`` and
    ``task×shape/*/*``; empty groups are omitted.
    """
    num = len(values["det_iou"])
    labels = {k: np.asarray(list(v), dtype=object) for k, v in groups.items()}
    summary: OrderedDict = OrderedDict(overall=_aggregate(values, np.arange(num)))
    for key in ("task_type", "size_category", "shape_category"):
        if key not in labels:
            continue
        for value in group_values[key]:
            index = np.flatnonzero(labels[key] == value)
            if index.size:
                summary[f"{GROUP_PREFIX[key]}/{value}"] = _aggregate(values, index)
    if "task_type" in labels:
        for task in group_values["task_type"]:
            for key in ("size_category", "shape_category"):
                if key not in labels:
                    continue
                for value in group_values[key]:
                    index = np.flatnonzero((labels["task_type"] == task) & (labels[key] == value))
                    if index.size:
                        summary[f"task×{GROUP_PREFIX[key]}/{task}/{value}"] = _aggregate(values, index)
    return summary
