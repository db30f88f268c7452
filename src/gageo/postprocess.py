"""From the network's raw outputs to one answer per sample: the best object query and its box, mask and score.

With several object queries (``num_object_tokens`` > 1) the answer is the query with the highest
``bbox_scores`` (``class_logits`` when the scores are absent), the official evaluator's rule. The
evaluator (``gageo.metrics.geoloc``), the qualitative grids (``gageo.viz.grid``) and the inference pipeline
(``gageo.inference.pipeline``, behind the predictor, the demo, area search and the export check) all pick it
here with :func:`select_best`, so what a user sees is what was measured. Pixel boxes in an image of any size
come from :func:`box_to_image_xyxy`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

__all__ = ["BestQuery", "best_query_index", "select_best", "box_to_image_xyxy"]


def best_query_index(outputs: Mapping[str, Any]) -> Tensor:
    """Index [B] (int64) of each sample's most confident object query."""
    boxes = outputs["pred_boxes"]
    if boxes.dim() != 3:
        raise ValueError(f"outputs['pred_boxes'] must be [B,Q,4]; got {tuple(boxes.shape)}")
    if boxes.shape[1] == 1:
        return torch.zeros(boxes.shape[0], dtype=torch.long, device=boxes.device)
    scores = outputs.get("bbox_scores")
    if scores is None:
        scores = outputs["class_logits"][..., 0]
    return scores.argmax(dim=1)


@dataclass(frozen=True)
class BestQuery:
    """The chosen query of each of B samples: ``index`` [B], ``box_cxcywh`` [B,4] normalised,
    ``mask_logits`` [B,H,W] (None when the outputs have no masks), ``score`` [B] (``bbox_scores``;
    None when absent)."""

    index: Tensor
    box_cxcywh: Tensor
    mask_logits: Tensor | None
    score: Tensor | None


def select_best(outputs: Mapping[str, Any]) -> BestQuery:
    """The best object query of every sample (:func:`best_query_index`) and what it predicts."""
    index = best_query_index(outputs)
    rows = torch.arange(index.shape[0], device=index.device)
    masks = outputs.get("mask_logits")
    scores = outputs.get("bbox_scores")
    return BestQuery(index=index, box_cxcywh=outputs["pred_boxes"][rows, index],
                     mask_logits=None if masks is None else masks[rows, index],
                     score=None if scores is None else scores[rows, index])


def box_to_image_xyxy(box_cxcywh: Any, width: float, height: float) -> tuple[float, float, float, float]:
    """A normalised (cx, cy, w, h) box in pixels (x1, y1, x2, y2) of a ``width`` x ``height`` image,
    clipped to the image."""
    cx, cy, bw, bh = (float(v) for v in box_cxcywh)
    x1, x2 = (min(max(v, 0.0), float(width)) for v in ((cx - bw / 2) * width, (cx + bw / 2) * width))
    y1, y2 = (min(max(v, 0.0), float(height)) for v in ((cy - bh / 2) * height, (cy + bh / 2) * height))
    return x1, y1, x2, y2
