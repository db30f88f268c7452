"""Qualitative grids straight from a batch and the network's outputs (the model-resolution S frame).

``grid_rows_from_batch(batch, outputs, n, prompt_type)`` turns the first ``n`` samples into rows of
``gageo.viz.overlay.qualitative_grid``: the query with its prompt (``prompt_point`` / ``prompt_box`` /
``prompt_mask``, S pixels), the reference with the ground truth (``target_box`` normalised cxcywh,
``target_mask``, ``camera_position`` where ``has_pose``, heading from ``rotation`` where ``has_rotation``)
and the reference with the prediction (the best-scoring object query's box and mask (logit > 0), the
soft-argmax position and the heading from ``rotation_matrix``). Each row is labelled with the sample id,
setup and the box IoU. ``grid_from_batch`` renders them; ``save_grid`` writes the PNG.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gageo.viz.overlay import qualitative_grid, save_png

__all__ = ["grid_rows_from_batch", "grid_from_batch", "save_grid", "box_iou_xyxy"]


def _image(t: Tensor) -> np.ndarray:
    return (t.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)


def _cxcywh_to_xyxy(box: Tensor, size: int) -> list[float]:
    cx, cy, w, h = (float(v) for v in box.detach().float().cpu())
    return [(cx - w / 2) * size, (cy - h / 2) * size, (cx + w / 2) * size, (cy + h / 2) * size]


def box_iou_xyxy(a: list[float], b: list[float]) -> float:
    """IoU of two pixel xyxy boxes (for row labels; the metrics use the official float32 rules)."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def grid_rows_from_batch(batch: Mapping[str, Any], outputs: Mapping[str, Tensor], n: int | None = None,
                         prompt_type: str | None = None) -> list[dict[str, Any]]:
    """Rows (query / prompt / ground truth / prediction) of the first ``n`` samples of a batch."""
    prompt_type = prompt_type or batch.get("prompt_type") or "point"
    if prompt_type not in ("point", "box", "mask"):
        raise ValueError(f"grid_rows_from_batch: unknown prompt type {prompt_type!r}")
    size = int(batch["reference_image"].shape[-1])
    count = batch["reference_image"].shape[0] if n is None else min(int(n), batch["reference_image"].shape[0])
    meta = batch.get("meta") or {}
    setups = batch.get("setup") or [None] * count
    scores = outputs["bbox_scores"].detach()
    rows = []
    for i in range(count):
        if prompt_type == "point":
            prompt: Any = batch["prompt_point"][i].tolist()
        elif prompt_type == "box":
            prompt = batch["prompt_box"][i].tolist()
        else:
            prompt = (batch["prompt_mask"][i, 0] > 0.5).cpu().numpy()
        gt: dict[str, Any] = {}
        if "target_box" in batch:
            gt["box_xyxy"] = _cxcywh_to_xyxy(batch["target_box"][i], size)
        if "target_mask" in batch:
            gt["mask"] = (batch["target_mask"][i, 0] > 0.5).cpu().numpy()
        has_pose = bool(batch["has_pose"][i]) if "has_pose" in batch else "camera_position" in batch
        if has_pose and "camera_position" in batch:
            gt["camera_xy"] = (batch["camera_position"][i].float().cpu() * size).tolist()
            if "rotation" in batch and ("has_rotation" not in batch or bool(batch["has_rotation"][i])):
                gt["heading_xy"] = batch["rotation"][i].float().cpu().numpy()[:2, 2]
        k = int(torch.argmax(scores[i]))
        pred: dict[str, Any] = {
            "box_xyxy": _cxcywh_to_xyxy(outputs["pred_boxes"][i, k], size),
            "mask": (outputs["mask_logits"][i, k] > 0).cpu().numpy(),
            "score": float(scores[i, k]),
        }
        if "position" in outputs:
            pred["camera_xy"] = (outputs["position"][i].detach().float().cpu() * size).tolist()
        if "rotation_matrix" in outputs:
            pred["heading_xy"] = outputs["rotation_matrix"][i].detach().float().cpu().numpy()[:2, 2]
        label = [str(meta["id"][i]) if meta.get("id") else f"#{i}", setups[i] or "", prompt_type]
        if "box_xyxy" in gt:
            label.append(f"IoU {box_iou_xyxy(gt['box_xyxy'], pred['box_xyxy']):.2f}")
        label.append(f"score {pred['score']:.2f}")
        rows.append({"query": _image(batch["query_image"][i]), "reference": _image(batch["reference_image"][i]),
                     "prompt_type": prompt_type, "prompt": prompt, "gt": gt, "pred": pred,
                     "label": "  ".join(x for x in label if x)})
    return rows


def grid_from_batch(batch: Mapping[str, Any], outputs: Mapping[str, Tensor], n: int = 8,
                    prompt_type: str | None = None, cell: int = 192) -> np.ndarray:
    """uint8 RGB grid ``[rows*(cell+label+4), 3*cell+8, 3]`` of the first ``n`` samples."""
    return qualitative_grid(grid_rows_from_batch(batch, outputs, n, prompt_type), cell=cell)


def save_grid(path: str | Path, batch: Mapping[str, Any], outputs: Mapping[str, Tensor], n: int = 8,
              prompt_type: str | None = None, cell: int = 192) -> Path:
    """Render ``grid_from_batch`` and write it as PNG; returns the path."""
    save_png(path, grid_from_batch(batch, outputs, n, prompt_type, cell))
    return Path(path)
