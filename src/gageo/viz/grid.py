"""Qualitative grids straight from a batch and the network's outputs (the model-resolution S frame).

``grid_rows_from_batch(batch, outputs, n, prompt_type)`` turns the first ``n`` samples into rows of
``gageo.viz.overlay.qualitative_grid``: the query with its prompt (``prompt_point`` / ``prompt_box`` /
``prompt_mask``, S pixels), the reference with the ground truth (``target_box`` normalised cxcywh,
``target_mask``, ``camera_position`` where ``has_pose``, heading from ``rotation`` where ``has_rotation``)
and the reference with the prediction (the best object query of ``gageo.postprocess``: its box as the
evaluator sanitises it, its mask (logit > 0), the soft-argmax position and the heading from
``rotation_matrix``). Each row is labelled with the sample id, setup and the box IoU by the evaluator's rule
(``gageo.box_ops.evaluator_box_iou``), so the label is the number the metrics count. ``grid_from_batch`` renders them; ``save_grid`` writes the PNG.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from gageo.box_ops import clip_xyxy, cxcywh_norm_to_xyxy_px, evaluator_box_iou
from gageo.models.io import PROMPT_TYPES
from gageo.postprocess import select_best
from gageo.viz.overlay import qualitative_grid, save_png

__all__ = ["grid_rows_from_batch", "grid_from_batch", "save_grid"]


def _image(t: Tensor) -> np.ndarray:
    return (t.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)


def grid_rows_from_batch(batch: Mapping[str, Any], outputs: Mapping[str, Tensor], n: int | None = None,
                         prompt_type: str | None = None) -> list[dict[str, Any]]:
    """Rows (query / prompt / ground truth / prediction) of the first ``n`` samples of a batch."""
    prompt_type = prompt_type or batch.get("prompt_type") or "point"
    if prompt_type not in PROMPT_TYPES:
        raise ValueError(f"grid_rows_from_batch: unknown prompt type {prompt_type!r}")
    size = int(batch["reference_image"].shape[-1])
    count = batch["reference_image"].shape[0] if n is None else min(int(n), batch["reference_image"].shape[0])
    meta = batch.get("meta") or {}
    setups = batch.get("setup") or [None] * count
    best = select_best({k: v.detach() if isinstance(v, Tensor) else v for k, v in outputs.items()
                        if k in ("pred_boxes", "class_logits", "bbox_scores", "mask_logits")})
    pred_boxes = best.box_cxcywh.float().cpu().numpy()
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
            gt_px = cxcywh_norm_to_xyxy_px(batch["target_box"][i].float().cpu().numpy(), size)
            gt["box_xyxy"] = clip_xyxy(gt_px, size)[0].tolist()
        if "target_mask" in batch:
            gt["mask"] = (batch["target_mask"][i, 0] > 0.5).cpu().numpy()
        has_pose = bool(batch["has_pose"][i]) if "has_pose" in batch else "camera_position" in batch
        if has_pose and "camera_position" in batch:
            gt["camera_xy"] = (batch["camera_position"][i].float().cpu() * size).tolist()
            if "rotation" in batch and ("has_rotation" not in batch or bool(batch["has_rotation"][i])):
                gt["heading_xy"] = batch["rotation"][i].float().cpu().numpy()[:2, 2]
        iou, pred_xyxy = evaluator_box_iou(pred_boxes[i], gt.get("box_xyxy", np.zeros(4, np.float32)), size)
        pred: dict[str, Any] = {
            "box_xyxy": pred_xyxy[0].tolist(),
            "mask": (best.mask_logits[i] > 0).cpu().numpy(),
            "score": float(best.score[i]) if best.score is not None else float("nan"),
        }
        if "position" in outputs:
            pred["camera_xy"] = (outputs["position"][i].detach().float().cpu() * size).tolist()
        if "rotation_matrix" in outputs:
            pred["heading_xy"] = outputs["rotation_matrix"][i].detach().float().cpu().numpy()[:2, 2]
        label = [str(meta["id"][i]) if meta.get("id") else f"#{i}", setups[i] or "", prompt_type]
        if "box_xyxy" in gt:
            label.append(f"IoU {float(iou[0]):.2f}")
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
