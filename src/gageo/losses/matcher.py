"""Hungarian matching of the box queries to the single target object of each sample (DETR-style).

Cost per query = ``cost_bbox`` * L1(cxcywh) - ``cost_giou`` * GIoU - ``cost_class`` * sigmoid(objectness).
The official code solves each sample with ``scipy.optimize.linear_sum_assignment``. With one target per
sample the cost matrix is Q x 1, and its optimal assignment is the query of least cost; among equal costs
scipy's solver keeps the lowest query index (it scans the queries from the last one and takes a tie over an
unassigned one), which is ``argmin``'s first minimum. So the whole batch is matched with one ``argmin`` on
the device, with no transfer; scipy is used only where a cost is not finite (where it raises, as the
official code would). With one query the match is trivially query 0.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from gageo.box_ops import box_cxcywh_to_xyxy, box_iou_and_giou
from gageo.losses.functional import (
    sanitize_class_logits,
    sanitize_pred_boxes,
    validate_target_boxes,
)


class HungarianMatcher(nn.Module):
    """Assign one query per sample. ``forward(pred_boxes [B,Q,4], class_logits [B,Q,1], target_box [B,4])``
    returns the matched query index per sample, int64 [B] (on the input device)."""

    def __init__(self, cost_class: float = 1.0, cost_bbox: float = 5.0, cost_giou: float = 2.0):
        super().__init__()
        self.cost_class = float(cost_class)
        self.cost_bbox = float(cost_bbox)
        self.cost_giou = float(cost_giou)

    def cost_matrix(self, pred_boxes: Tensor, class_logits: Tensor, target_box: Tensor) -> Tensor:
        """Matching cost [B,Q] of every query against its sample's target.

        In the official dtypes (``docs/precision.md``): the L1 cost in float32 (the official ``cdist`` of
        ``.float()`` inputs, ``utils/losses.py:66``); the GIoU cost on the predictions' corners in their own
        dtype, promoted by the float32 target; the objectness sigmoid in the logits' dtype.
        """
        pred = sanitize_pred_boxes(pred_boxes)
        target = validate_target_boxes(target_box).float()[:, None, :].expand(pred.shape)
        cost_bbox = (pred.float() - target).abs().sum(-1)
        _, giou = box_iou_and_giou(box_cxcywh_to_xyxy(pred), box_cxcywh_to_xyxy(target))
        prob = sanitize_class_logits(class_logits).sigmoid()[..., 0]
        return self.cost_bbox * cost_bbox - self.cost_giou * giou - self.cost_class * prob

    @staticmethod
    def check_inputs(pred_boxes: Tensor, class_logits: Tensor) -> None:
        """Raise ``ValueError`` unless ``pred_boxes`` is [B,Q,4] and ``class_logits`` [B,Q,...]."""
        if pred_boxes.dim() != 3 or pred_boxes.shape[-1] != 4:
            raise ValueError(f"pred_boxes must be [B,Q,4]; got {tuple(pred_boxes.shape)}")
        if class_logits.shape[:2] != pred_boxes.shape[:2]:
            raise ValueError(
                f"class_logits {tuple(class_logits.shape)} does not match pred_boxes {tuple(pred_boxes.shape)}"
            )

    @torch.no_grad()
    def forward(self, pred_boxes: Tensor, class_logits: Tensor, target_box: Tensor) -> Tensor:
        self.check_inputs(pred_boxes, class_logits)
        if pred_boxes.shape[1] == 1:
            return torch.zeros(pred_boxes.shape[0], dtype=torch.long, device=pred_boxes.device)
        costs = self.cost_matrix(pred_boxes, class_logits, target_box)
        if bool(torch.isfinite(costs).all()):
            return costs.argmin(dim=1)
        return self.scipy_assignment(costs).to(pred_boxes.device)

    @staticmethod
    def scipy_assignment(costs: Tensor) -> Tensor:
        """The official per-sample ``linear_sum_assignment`` of a [B,Q] cost (one target per sample) -> [B]."""
        costs = costs.cpu().numpy()
        matched = np.empty(costs.shape[0], dtype=np.int64)
        for sample, cost in enumerate(costs):
            rows, _ = linear_sum_assignment(cost[:, None])
            matched[sample] = rows[0]
        return torch.from_numpy(matched)
