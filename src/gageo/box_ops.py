"""Box operations shared by the criterion, the evaluator, the grids and the predictor.

Two families, each with the arithmetic its users must reproduce bit for bit: the differentiable torch ops
of the training criterion and matcher (DETR's IoU / GIoU without epsilon, taken element-wise on aligned
boxes), and the numpy ops of the official evaluator (``evaluate_cmaloc.py``: float32 corners, clipping to
[0, S-1], re-ordering with a 1-px minimum, float64 intersection over float32 areas + 1e-16). Anything that
shows a user an IoU (grid labels, ``predict`` against a ground truth) goes through the evaluator's rule, so
it cannot disagree with the metrics. Conventions: ``cxcywh`` = (centre x, centre y, width, height),
``xyxy`` = (x1, y1, x2, y2); normalised boxes are in [0, 1] of the image side, pixel boxes in pixels.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "box_cxcywh_to_xyxy", "box_iou_and_giou", "cxcywh_norm_to_xyxy_px", "clip_xyxy", "sanitize_xyxy",
    "box_iou_px", "evaluator_box_iou",
]


# ---------------------------------------------------------------------- torch (training)
def box_cxcywh_to_xyxy(boxes: Tensor) -> Tensor:
    """(cx, cy, w, h) -> (x1, y1, x2, y2), same units; works on any leading shape."""
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)


def box_iou_and_giou(boxes1_xyxy: Tensor, boxes2_xyxy: Tensor) -> tuple[Tensor, Tensor]:
    """Element-wise IoU and generalised IoU of two aligned sets of xyxy boxes [..., 4] -> ([...], [...]).

    Same arithmetic as DETR's pairwise ``box_iou`` / ``generalized_box_iou`` (no epsilon), taken on the
    diagonal only, so it matches the official values while costing O(N) instead of O(N^2).
    """
    area1 = (boxes1_xyxy[..., 2] - boxes1_xyxy[..., 0]) * (boxes1_xyxy[..., 3] - boxes1_xyxy[..., 1])
    area2 = (boxes2_xyxy[..., 2] - boxes2_xyxy[..., 0]) * (boxes2_xyxy[..., 3] - boxes2_xyxy[..., 1])
    lt = torch.max(boxes1_xyxy[..., :2], boxes2_xyxy[..., :2])
    rb = torch.min(boxes1_xyxy[..., 2:], boxes2_xyxy[..., 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area1 + area2 - inter
    iou = inter / union
    enclose_lt = torch.min(boxes1_xyxy[..., :2], boxes2_xyxy[..., :2])
    enclose_rb = torch.max(boxes1_xyxy[..., 2:], boxes2_xyxy[..., 2:])
    enclose_wh = (enclose_rb - enclose_lt).clamp(min=0)
    enclose = enclose_wh[..., 0] * enclose_wh[..., 1]
    return iou, iou - (enclose - union) / enclose


# ---------------------------------------------------------------------- numpy (official evaluator)
def cxcywh_norm_to_xyxy_px(boxes: np.ndarray, image_size: int) -> np.ndarray:
    """Normalised (cx, cy, w, h) [N,4] -> pixel (x1, y1, x2, y2) [N,4], every step in float32."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    cx, cy, w, h = boxes.T
    half_w, half_h = w / 2, h / 2  # separate steps: no fused multiply-add, as in the official code
    return np.stack(
        [(cx - half_w) * image_size, (cy - half_h) * image_size, (cx + half_w) * image_size,
         (cy + half_h) * image_size], axis=1
    ).astype(np.float32)


def clip_xyxy(boxes: np.ndarray, image_size: int) -> np.ndarray:
    """Clip pixel xyxy boxes [N,4] to [0, S-1] (float32)."""
    return np.clip(np.asarray(boxes, dtype=np.float32), 0, image_size - 1).astype(np.float32)


def sanitize_xyxy(boxes: np.ndarray, image_size: int) -> np.ndarray:
    """Official prediction sanitising: clip to [0, S-1], swap reversed corners, enforce a 1-px minimum."""
    clipped = clip_xyxy(boxes, image_size).astype(np.float64)
    x1 = np.minimum(clipped[:, 0], clipped[:, 2])
    x2 = np.maximum(clipped[:, 0], clipped[:, 2])
    y1 = np.minimum(clipped[:, 1], clipped[:, 3])
    y2 = np.maximum(clipped[:, 1], clipped[:, 3])
    limit = float(image_size - 1)
    x2 = np.where(x2 <= x1, np.minimum(limit, x1 + 1.0), x2)
    y2 = np.where(y2 <= y1, np.minimum(limit, y1 + 1.0), y2)
    return np.stack([x1, y1, x2, y2], axis=1).astype(np.float32)


def box_iou_px(pred_xyxy: np.ndarray, gt_xyxy: np.ndarray) -> np.ndarray:
    """Official IoU [N] (float64): float64 intersection, float32 areas, + 1e-16 in the denominator."""
    a = np.asarray(pred_xyxy, dtype=np.float32).reshape(-1, 4)
    b = np.asarray(gt_xyxy, dtype=np.float32).reshape(-1, 4)
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    ix1, iy1 = np.maximum(a64[:, 0], b64[:, 0]), np.maximum(a64[:, 1], b64[:, 1])
    ix2, iy2 = np.minimum(a64[:, 2], b64[:, 2]), np.minimum(a64[:, 3], b64[:, 3])
    inter = np.maximum(0.0, ix2 - ix1) * np.maximum(0.0, iy2 - iy1)

    def area(box: np.ndarray) -> np.ndarray:
        width = (box[:, 2] - box[:, 0]).astype(np.float64)  # float32 difference, then promoted
        height = (box[:, 3] - box[:, 1]).astype(np.float64)
        return np.maximum(0.0, width) * np.maximum(0.0, height)

    return inter / (area(a) + area(b) - inter + 1e-16)


def evaluator_box_iou(pred_cxcywh: np.ndarray, gt_xyxy_px: np.ndarray, image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The evaluator's detection IoU [N] of normalised predictions against pixel ground truths at
    ``image_size``, and the sanitised predicted pixel boxes [N,4] it was measured on."""
    pred_xyxy = sanitize_xyxy(cxcywh_norm_to_xyxy_px(pred_cxcywh, image_size), image_size)
    gt_xyxy = clip_xyxy(np.asarray(gt_xyxy_px, dtype=np.float32).reshape(-1, 4), image_size)
    return box_iou_px(pred_xyxy, gt_xyxy), pred_xyxy
