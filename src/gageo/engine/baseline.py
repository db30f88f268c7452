"""The mean-box baseline reported beside the model in every test table.

The baseline predicts, for every sample, the mean training target box (filled as its mask), the camera at
the tile centre and the identity rotation. :func:`mean_target_box` computes that box from the training
records the data module names (``GeoLocDataModule.baseline_dataset()``); :func:`mean_box_outputs` shapes
the prediction as network outputs (``gageo.models.io.NetOutputs``) so the same metrics score it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset, Subset

__all__ = ["box_mask_logits", "mean_box_outputs", "mean_target_box"]


def mean_target_box(dataset: Dataset | None, seed: int = 0) -> Tensor | None:
    """Mean normalised cxcywh target box [4] of ``dataset``'s samples: one deterministic pass of their
    training-crop geometry (no pixel decoded), crop offsets drawn in order from a generator seeded ``seed``.

    ``dataset``: a ``Subset`` of a dataset with ``target_box(index, generator)`` (``CMALocDataset``; its
    indices, in order) or such a dataset itself (all its samples); None gives None (no baseline). Raises
    ``ValueError`` when there is no sample to average.
    """
    if dataset is None:
        return None
    if isinstance(dataset, Subset):
        base, indices = dataset.dataset, list(dataset.indices)
    else:
        base, indices = dataset, list(range(len(dataset)))  # type: ignore[arg-type]
    if not indices:
        raise ValueError(f"no training records in {getattr(base, 'json_file', base)} to average")
    generator = torch.Generator().manual_seed(int(seed))
    return torch.stack([base.target_box(i, generator) for i in indices]).mean(dim=0)


def box_mask_logits(boxes_cxcywh: Tensor, size: int, scale: float = 20.0) -> Tensor:
    """Mask logits [B,1,S,S] of filled boxes (normalised cxcywh [B,4]): +scale inside, -scale outside."""
    coords = (torch.arange(size, device=boxes_cxcywh.device, dtype=torch.float32) + 0.5) / size
    cx, cy, w, h = boxes_cxcywh.float().unbind(-1)
    inside_x = (coords[None] >= (cx - w / 2)[:, None]) & (coords[None] <= (cx + w / 2)[:, None])
    inside_y = (coords[None] >= (cy - h / 2)[:, None]) & (coords[None] <= (cy + h / 2)[:, None])
    inside = inside_y[:, :, None] & inside_x[:, None, :]
    return (inside.float() * 2.0 - 1.0)[:, None] * scale


def mean_box_outputs(mean_box: Tensor, batch: Mapping[str, Any], image_size: int) -> dict[str, Tensor]:
    """Network-shaped outputs of the mean-box baseline: the mean training box (filled as its mask),
    camera at the tile centre, identity rotation. Used for the baseline row of every table."""
    ref = batch["reference_image"]
    b = ref.shape[0]
    box = mean_box.to(ref.device, torch.float32).reshape(1, 4).expand(b, 4)
    ones = torch.ones(b, 1, device=ref.device)
    return {
        "pred_boxes": box[:, None, :].clone(),
        "class_logits": ones[:, :, None] * 10.0,
        "bbox_scores": ones.clone(),
        "mask_logits": box_mask_logits(box, image_size),
        "iou_pred": ones.clone(),
        "position": torch.full((b, 2), 0.5, device=ref.device),
        "rotation_matrix": torch.eye(3, device=ref.device).expand(b, 3, 3).clone(),
    }
