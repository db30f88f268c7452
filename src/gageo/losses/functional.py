"""Stateless loss terms and box geometry used by the GAGeo criterion, written to agree with the official code.

Each function here is one term of the paper's objective (``research/datasets_metrics.md`` §1.7) or a box
helper it needs; the criterion (``gageo.losses.criterion``) decides which terms run and how they are
weighted. Boxes are normalised ``(cx, cy, w, h)`` unless a name says ``xyxy``. Terms that can be masked per
sample take a boolean ``valid`` [B] and stay connected to the graph (a zero, never a constant) when no
sample is valid, so DDP never sees unused parameters.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

# Official clamp of the rotation cosine: identical rotations give acos(1 - 1e-7) = 0.0256 deg, not 0.
ROTATION_COS_EPS = 1e-7


def sanitize_pred_boxes(boxes: Tensor) -> Tensor:
    """Predicted cxcywh made finite and clamped to [0, 1] (official; NaN -> 0.5)."""
    return torch.nan_to_num(boxes, nan=0.5, posinf=1.0, neginf=0.0).clamp(0.0, 1.0)


def validate_target_boxes(boxes: Tensor, field: str = "target_box") -> Tensor:
    """Check normalised cxcywh targets (within [-1e-4, 1+1e-4], w and h > 0) and clamp them to [0, 1].

    A bad target is a data bug, so it raises (naming the field and the first bad sample) instead of being
    silently repaired, as the official criterion does.
    """
    boxes = torch.nan_to_num(boxes, nan=0.5, posinf=1.0, neginf=0.0)
    bad = (boxes < -1e-4).any(-1) | (boxes > 1.0 + 1e-4).any(-1) | (boxes[..., 2:] <= 0).any(-1)
    if bool(bad.any()):
        index = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"batch[{field!r}][{index}] = {boxes[index].tolist()}: expected normalised (cx, cy, w, h) in [0, 1] "
            "with w, h > 0; check the dataset's crop / resize box clipping"
        )
    return boxes.clamp(0.0, 1.0)


def sanitize_class_logits(logits: Tensor) -> Tensor:
    """Objectness logits made finite (official: NaN -> 0, +-inf -> +-30)."""
    return torch.nan_to_num(logits, nan=0.0, posinf=30.0, neginf=-30.0)


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Sigmoid focal loss (RetinaNet) per element, same shape as ``logits`` (reduce it as the caller needs)."""
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * ((1 - p_t) ** gamma)
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss


def sigmoid_focal_loss_sum(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Sigmoid focal loss (RetinaNet), **summed** over all elements; the caller divides by the box count."""
    return sigmoid_focal_loss(logits, targets, alpha, gamma).sum()


def resize_target_mask(target_mask: Tensor, size: tuple[int, int]) -> Tensor:
    """[B,1,H,W] or [B,H,W] mask -> {0,1} float [B,h,w] at the prediction size.

    Official rule: bilinear (align_corners=False) when the size differs, then > 0.5.
    """
    mask = target_mask.float()
    if mask.dim() == 3:
        mask = mask.unsqueeze(1)
    if mask.dim() != 4 or mask.shape[1] != 1:
        raise ValueError(f"batch['target_mask'] must be [B,1,H,W]; got {tuple(target_mask.shape)}")
    if tuple(mask.shape[-2:]) != tuple(size):
        mask = F.interpolate(mask, size=size, mode="bilinear", align_corners=False)
    return (mask.squeeze(1) > 0.5).float()


def dice_loss(prob: Tensor, target: Tensor, smooth: float = 1.0) -> Tensor:
    """Mean over the batch of 1 - (2 sum(p t) + smooth) / (sum(p) + sum(t) + smooth); inputs [B,H,W]."""
    return dice_loss_layers(prob[None], target, smooth)[0]


def dice_loss_layers(prob: Tensor, target: Tensor, smooth: float = 1.0) -> Tensor:
    """:func:`dice_loss` of each layer at once: ``prob`` [L,B,H,W], ``target`` [B,H,W] (or [L,B,H,W]) -> [L]."""
    prob, target = prob.flatten(2), target.flatten(-2)
    dice = (2.0 * (prob * target).sum(-1) + smooth) / (prob.sum(-1) + target.sum(-1) + smooth)
    return (1.0 - dice).mean(-1)


def heatmap_target(position: Tensor, height: int, width: int, sigma: float) -> tuple[Tensor, Tensor, Tensor]:
    """Gaussian target on the ``linspace(0, 1, n)`` grid with the nearest cell forced to 1.

    Returns (target [B,H,W], center_row [B], center_col [B]); ``position`` is normalised (x, y) [B,2].
    """
    dtype, device = position.dtype, position.device
    ys = torch.linspace(0, 1, height, device=device, dtype=dtype)
    xs = torch.linspace(0, 1, width, device=device, dtype=dtype)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    tx = position[:, 0].view(-1, 1, 1)
    ty = position[:, 1].view(-1, 1, 1)
    sigma = max(float(sigma), 1e-6)
    dist_sq = (grid_x.unsqueeze(0) - tx) ** 2 + (grid_y.unsqueeze(0) - ty) ** 2
    target = torch.exp(-dist_sq / (2.0 * sigma * sigma)).clamp_(0.0, 1.0)
    col = torch.round(position[:, 0] * (width - 1)).long().clamp_(0, width - 1)
    row = torch.round(position[:, 1] * (height - 1)).long().clamp_(0, height - 1)
    target[torch.arange(position.shape[0], device=device), row, col] = 1.0
    return target, row, col


def heatmap_focal_loss(
    logits: Tensor,
    position: Tensor,
    valid: Tensor | None = None,
    sigma: float = 0.05,
    alpha: float = 2.0,
    beta: float = 4.0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """CornerNet-style focal loss on the position logit map, damped with log1p (official GAGeo).

    ``logits`` [B,H,W] (pre-sigmoid, before upsampling), ``position`` [B,2] normalised GT (x, y),
    ``valid`` [B] bool (samples without pose GT add nothing). Computed in float32 with log-sigmoid via
    softplus. Returns (loss, target [B,H,W], center_row [B], center_col [B]).
    """
    if logits.dim() != 3:
        raise ValueError(f"heatmap_logits must be [B,H,W]; got {tuple(logits.shape)}")
    loss, target, row, col = heatmap_focal_loss_layers(logits[None], position, valid, sigma, alpha, beta)
    return loss[0], target, row, col


def heatmap_focal_loss_layers(
    logits: Tensor,
    position: Tensor,
    valid: Tensor | None = None,
    sigma: float = 0.05,
    alpha: float = 2.0,
    beta: float = 4.0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`heatmap_focal_loss` of L layers at once: ``logits`` [L,B,H,W] -> (loss [L], target [B,H,W],
    center_row [B], center_col [B]); the target and its positive count are built once for all layers."""
    logits = logits.float()
    if logits.dim() != 4:
        raise ValueError(f"heatmap_logits must be [L,B,H,W]; got {tuple(logits.shape)}")
    _, batch, height, width = logits.shape
    target, row, col = heatmap_target(position.float(), height, width, sigma)
    pred = torch.sigmoid(logits)
    pos_inds = (target >= 1.0).float()
    neg_inds = (target < 1.0).float()
    if valid is not None:
        keep = valid.to(logits.device, torch.float32).view(batch, 1, 1)
        pos_inds = pos_inds * keep
        neg_inds = neg_inds * keep
    neg_weights = torch.pow(1.0 - target, beta)
    log_p = -F.softplus(-logits)
    log_not_p = -F.softplus(logits)
    pos_loss = log_p * torch.pow(1.0 - pred, alpha) * pos_inds
    neg_loss = log_not_p * torch.pow(pred, alpha) * (neg_weights * neg_inds)
    num_pos = pos_inds.sum().clamp_min(1.0)
    focal = -(pos_loss.sum((1, 2, 3)) + neg_loss.sum((1, 2, 3))) / num_pos
    return torch.log1p(focal), target, row, col


def rotation_cosine(pred_rotation: Tensor, target_rotation: Tensor, eps: float = ROTATION_COS_EPS) -> Tensor:
    """cos of the SO(3) geodesic angle, (tr(R_pred^T R_gt) - 1) / 2 clamped to [-1+eps, 1-eps]; [B,3,3] -> [B]."""
    diff = pred_rotation.transpose(-2, -1) @ target_rotation
    trace = diff[..., 0, 0] + diff[..., 1, 1] + diff[..., 2, 2]
    return torch.clamp((trace - 1.0) / 2.0, -1.0 + eps, 1.0 - eps)


def rotation_geodesic_angle(pred_rotation: Tensor, target_rotation: Tensor, eps: float = ROTATION_COS_EPS) -> Tensor:
    """Per-sample geodesic rotation angle in **radians** [B] (for logging; degrees = ``torch.rad2deg``)."""
    return torch.acos(rotation_cosine(pred_rotation, target_rotation, eps))


def masked_mean(values: Tensor, valid: Tensor | None) -> Tensor:
    """Mean of ``values`` [B] over ``valid`` samples; a connected zero when none is valid."""
    if valid is None:
        return values.mean()
    valid = valid.to(values.device)
    total = torch.where(valid, values, torch.zeros_like(values)).sum()
    return total / valid.sum().clamp_min(1).to(values.dtype)


def masked_mean_layers(values: Tensor, valid: Tensor | None) -> Tensor:
    """:func:`masked_mean` of each layer at once: ``values`` [L,B] -> [L]."""
    if valid is None:
        return values.mean(-1)
    valid = valid.to(values.device)
    total = torch.where(valid, values, torch.zeros_like(values)).sum(-1)
    return total / valid.sum().clamp_min(1).to(values.dtype)


# ---------------------------------------------------------------------------------- camera read-out options
# Position terms other than the official focal heatmap (``conf/camera_readout``; docs/camera_readout.md).
# Positions are normalised (x, y) in [0, 1]; the ground truth is clipped to [0, 1] as the metrics clip it,
# so a loss never asks for a position the metric would not score as exact.


def position_l1_loss_layers(position: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """L1 distance |dx| + |dy| of the read-out position per layer: ``position`` [L,B,2], ``target`` [B,2]
    -> [L], the mean over the ``valid`` samples (a connected zero when none is)."""
    error = (position.float() - target.float().clamp(0.0, 1.0)).abs().sum(-1)  # [L,B]
    return masked_mean_layers(error, valid)


def position_smooth_l1_loss_layers(position: Tensor, target: Tensor, valid: Tensor | None = None,
                                   beta: float = 0.05) -> Tensor:
    """Smooth L1 (Huber / beta, as ``torch.nn.functional.smooth_l1_loss``) of the read-out position per
    coordinate, summed over (x, y): [L,B,2] and [B,2] -> [L], the mean over the ``valid`` samples."""
    position = position.float()
    target = target.float().clamp(0.0, 1.0).expand_as(position)
    error = F.smooth_l1_loss(position, target, reduction="none", beta=float(beta)).sum(-1)  # [L,B]
    return masked_mean_layers(error, valid)


def heatmap_target_cell(position: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """(row [B], col [B]) of the position-map cell nearest to ``position`` [B,2] on the ``linspace(0, 1, n)``
    grid (the cell that :func:`heatmap_target` forces to 1)."""
    col = torch.round(position[:, 0].float() * (width - 1)).long().clamp_(0, width - 1)
    row = torch.round(position[:, 1].float() * (height - 1)).long().clamp_(0, height - 1)
    return row, col


def heatmap_cross_entropy_layers(logits: Tensor, position: Tensor, valid: Tensor | None = None) -> Tensor:
    """Spatial-softmax cross-entropy: the position logit map [L,B,H,W] as one softmax over its H·W cells,
    against the cell of ``position`` [B,2] (:func:`heatmap_target_cell`) -> [L], the mean over ``valid``."""
    logits = logits.float()
    if logits.dim() != 4:
        raise ValueError(f"heatmap_logits must be [L,B,H,W]; got {tuple(logits.shape)}")
    n_layers, batch, height, width = logits.shape
    row, col = heatmap_target_cell(position, height, width)
    cell = (row * width + col).to(logits.device)
    log_prob = torch.log_softmax(logits.reshape(n_layers, batch, height * width), dim=-1)
    nll = -log_prob.gather(-1, cell.view(1, batch, 1).expand(n_layers, batch, 1)).squeeze(-1)  # [L,B]
    return masked_mean_layers(nll, valid)
