"""The criterion's terms computed for every stage at once (the final outputs and each supervised layer).

The stages are checked one by one, in the order the official criterion visits them (so a malformed input
raises the same error), then each term is computed once for all the stages that share its input shapes:
the stage tensors are stacked on a leading layer axis L and every reduction keeps that axis, so each
stage's value is the number it would be alone (equal to float rounding; ``tests/test_train_step_equivalence.py``
checks it against the former per-stage loop, kept in ``benchmarks/bench_train_step.py``) with one set of
ops instead of one per stage. ``StagedTerms`` is the criterion's base class; it reads the settings
(matcher, focal / heatmap / Dice parameters) that ``GAGeoCriterion`` sets.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.box_ops import box_cxcywh_to_xyxy, box_iou_and_giou
from gageo.losses.functional import (
    dice_loss_layers,
    heatmap_cross_entropy_layers,
    heatmap_focal_loss_layers,
    masked_mean,
    masked_mean_layers,
    position_l1_loss_layers,
    position_smooth_l1_loss_layers,
    resize_target_mask,
    rotation_cosine,
    sanitize_class_logits,
    sanitize_pred_boxes,
    sigmoid_focal_loss,
)
from gageo.losses.matcher import HungarianMatcher

__all__ = ["GROUNDING_TERMS", "POSE_TERMS", "READOUT_TERMS", "StagedTerms"]

GROUNDING_TERMS: tuple[str, ...] = ("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice")
POSE_TERMS: tuple[str, ...] = ("loss_heatmap", "loss_rotation")
# The camera-position read-out options besides the official focal heatmap (conf/camera_readout): L1 /
# smooth L1 on the network's position read-out (``position``: the soft-argmax, or the geometric read-out
# when the camera head predicts a distance), spatial-softmax cross-entropy on the target cell. Supervised
# wherever the pose terms are (the final outputs and every supervised layer with pose heads).
READOUT_TERMS: tuple[str, ...] = ("loss_position_l1", "loss_position_smooth_l1", "loss_heatmap_ce")


class StagedTerms(nn.Module):
    """Per-stage loss terms and metric entries, stacked over stages (see the module docstring)."""

    matcher: HungarianMatcher
    focal_alpha: float
    focal_gamma: float
    heatmap_sigma: float
    heatmap_focal_alpha: float
    heatmap_focal_beta: float
    dice_smooth: float
    smooth_rotation: bool
    position_smooth_l1_beta: float

    def _check_stage(self, stage: dict, batch: Mapping, cache: dict) -> None:
        """Validate one stage's inputs (raising what the per-stage computation would) and record what it needs."""
        preds, terms, with_metrics, where = stage["preds"], stage["terms"], stage["with_metrics"], stage["where"]
        grounding = [t for t in terms if t in GROUNDING_TERMS]
        stage["match"] = bool(grounding) or with_metrics
        stage["mask"] = stage["heatmap"] = stage["rotation"] = False
        if stage["match"]:
            for key in ("pred_boxes", "class_logits"):
                if key not in preds:
                    raise KeyError(f"{where} has no {key!r}, needed by the box / class / mask terms")
            self.matcher.check_inputs(preds["pred_boxes"], preds["class_logits"])
            wants_mask = "loss_mask_bce" in terms or "loss_mask_dice" in terms
            if (wants_mask or with_metrics) and "mask_logits" in preds:
                mask_logits = preds["mask_logits"]
                if mask_logits.dim() != 4:
                    raise ValueError(f"{where}['mask_logits'] must be [B,Q,H,W]; got {tuple(mask_logits.shape)}")
                size = tuple(mask_logits.shape[-2:])
                if size not in cache["masks"]:
                    if "target_mask" not in batch:
                        raise KeyError("batch has no 'target_mask', needed by the mask terms")
                    cache["masks"][size] = resize_target_mask(batch["target_mask"].to(mask_logits.device), size)
                stage["mask"] = True
            elif wants_mask:
                raise KeyError(f"{where} has no 'mask_logits', needed by the mask terms")
        if "loss_heatmap" in terms or (with_metrics and "heatmap_logits" in preds and "camera_position" in batch):
            if "heatmap_logits" not in preds:
                raise KeyError(f"{where} has no 'heatmap_logits', needed by the heatmap term")
            if "camera_position" not in batch:
                raise KeyError("batch has no 'camera_position', needed by the heatmap term")
            logits = preds["heatmap_logits"]
            if "has_pose" not in cache:
                cache["has_pose"] = _flag(batch, "has_pose", logits)
            if logits.dim() != 3:
                raise ValueError(f"heatmap_logits must be [B,H,W]; got {tuple(logits.shape)}")
            stage["heatmap"] = True
        stage["readout"] = self._check_readout(stage, batch, cache)
        if "loss_rotation" in terms or (with_metrics and "rotation_matrix" in preds and "rotation" in batch):
            if "rotation_matrix" not in preds:
                raise KeyError(f"{where} has no 'rotation_matrix', needed by the rotation term")
            if "rotation" not in batch:
                raise KeyError("batch has no 'rotation', needed by the rotation term")
            if "has_rotation" not in cache:
                cache["has_rotation"] = _flag(batch, "has_rotation", preds["rotation_matrix"])
            stage["rotation"] = True

    def _stages(self, stages: list[dict], batch: Mapping, cache: dict) -> list[dict[str, Tensor]]:
        """Loss terms (and, for the stage with ``with_metrics``, the metric entries) of every stage."""
        for stage in stages:
            self._check_stage(stage, batch, cache)
        found: list[dict[str, Tensor]] = [{} for _ in stages]
        matched: dict[int, Tensor] = {}
        target_box = cache["target_box"]
        for group in _groups(stages, "match", lambda st: (st["preds"]["pred_boxes"], st["preds"]["class_logits"])):
            self._box_terms(stages, group, target_box, found, matched)
        for group in _groups(stages, "mask", lambda st: (st["preds"]["mask_logits"],)):
            self._mask_terms(stages, group, cache, found, matched)
        for group in _groups(stages, "heatmap", lambda st: (st["preds"]["heatmap_logits"],)):
            self._heatmap_terms(stages, group, batch, cache, found)
        for group in _groups(stages, "rotation", lambda st: (st["preds"]["rotation_matrix"],)):
            self._rotation_terms(stages, group, batch, cache, found)
        for group in _groups(stages, "readout", lambda st: (st["preds"]["position"], st["preds"]["heatmap_logits"])):
            self._readout_terms(stages, group, batch, cache, found)
        # every stage's entries in the order the per-stage computation produced them
        return [{k: f[k] for k in _ENTRY_ORDER if k in f} for f in found]

    def _box_terms(self, stages, group, target_box, found, matched) -> None:
        boxes_raw = _stack([stages[i]["preds"]["pred_boxes"] for i in group])  # [L,B,Q,4]
        logits_raw = _stack([stages[i]["preds"]["class_logits"] for i in group])  # [L,B,Q,1]
        n_layers, b, q = boxes_raw.shape[:3]
        index = self.matcher(boxes_raw.flatten(0, 1), logits_raw.flatten(0, 1),
                             target_box.repeat(n_layers, 1)).view(n_layers, b)
        num_boxes = max(b, 1)
        # the predictions' own dtype, as officially: L1 and GIoU are promoted to float32 by the float32
        # targets (L1 also by autocast), the corners of a bf16 box are bf16 (docs/precision.md)
        pred = sanitize_pred_boxes(boxes_raw)
        boxes = pred.gather(2, index[:, :, None, None].expand(n_layers, b, 1, 4)).squeeze(2)  # [L,B,4]
        target = target_box[None].expand(n_layers, b, 4)
        needs = set().union(*(stages[i]["terms"] for i in group))
        metrics_at = [j for j, i in enumerate(group) if stages[i]["with_metrics"]]
        values: dict[str, Tensor] = {}
        if "loss_bbox" in needs:
            values["loss_bbox"] = F.l1_loss(boxes, target, reduction="none").sum((1, 2)) / num_boxes
        if "loss_giou" in needs or metrics_at:
            iou, giou = box_iou_and_giou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(target))
            if "loss_giou" in needs:
                values["loss_giou"] = (1 - giou).sum(1) / num_boxes
        if "loss_class" in needs:
            logits = sanitize_class_logits(logits_raw)  # official: the logits' dtype, targets alike
            labels = torch.zeros_like(logits).scatter_(2, index[:, :, None, None], 1.0)
            values["loss_class"] = sigmoid_focal_loss(
                logits, labels, self.focal_alpha, self.focal_gamma
            ).sum((1, 2, 3)) / num_boxes
        for j, i in enumerate(group):
            matched[i] = index[j]
            out = found[i]
            for term, value in values.items():
                if term in stages[i]["terms"]:
                    out[term] = value[j]
        for j in metrics_at:
            out = found[group[j]]
            with torch.no_grad():
                box = boxes[j]
                out["bbox_iou"] = iou[j].mean().detach()
                out["bbox_giou"] = giou[j].mean().detach()
                out["bbox_center_l1"] = (box[:, :2] - target_box[:, :2]).abs().sum(-1).mean().detach()
                out["bbox_size_l1"] = (box[:, 2:] - target_box[:, 2:]).abs().sum(-1).mean().detach()
                out["bbox_pred_w_mean"] = box[:, 2].mean().detach()
                out["bbox_pred_h_mean"] = box[:, 3].mean().detach()
                out["bbox_tgt_w_mean"] = target_box[:, 2].mean().detach()
                out["bbox_tgt_h_mean"] = target_box[:, 3].mean().detach()

    def _mask_terms(self, stages, group, cache, found, matched) -> None:
        raw = [stages[i]["preds"]["mask_logits"] for i in group]
        if raw[0].shape[1] == 1:  # one query: the matched mask is a view, no gather
            logits = _stack([m[:, 0] for m in raw])
        else:
            rows = torch.arange(raw[0].shape[0], device=raw[0].device)
            logits = _stack([m[rows, matched[i]] for m, i in zip(raw, group)])
        # [L,B,h,w] in the logits' dtype, as officially: BCE is promoted to float32 by the float32 target (and
        # autocast); Dice's probabilities and their sum stay bf16 without autocast (docs/precision.md)
        target = cache["masks"][tuple(logits.shape[-2:])]
        needs = set().union(*(stages[i]["terms"] for i in group))
        prob = logits.sigmoid()
        values: dict[str, Tensor] = {}
        if "loss_mask_bce" in needs:
            values["loss_mask_bce"] = F.binary_cross_entropy_with_logits(
                logits, target.expand_as(logits), reduction="none").mean((1, 2, 3))
        if "loss_mask_dice" in needs:
            values["loss_mask_dice"] = dice_loss_layers(prob, target, self.dice_smooth)
        for j, i in enumerate(group):
            out = found[i]
            for term, value in values.items():
                if term in stages[i]["terms"]:
                    out[term] = value[j]
            if stages[i]["with_metrics"]:
                with torch.no_grad():
                    pred = (prob[j] > 0.5).float()
                    inter = (pred * target).sum(dim=(-2, -1))
                    union = pred.sum(dim=(-2, -1)) + target.sum(dim=(-2, -1)) - inter
                    out["mask_iou"] = (inter / (union + 1e-8)).mean().detach()

    def _heatmap_terms(self, stages, group, batch, cache, found) -> None:
        logits = _stack([stages[i]["preds"]["heatmap_logits"] for i in group])  # [L,B,P,P]
        target_pos = batch["camera_position"].to(logits.device, torch.float32)
        valid = cache["has_pose"]
        loss, _, row, col = heatmap_focal_loss_layers(
            logits, target_pos, valid, self.heatmap_sigma, self.heatmap_focal_alpha, self.heatmap_focal_beta
        )
        for j, i in enumerate(group):
            out = found[i]
            if "loss_heatmap" in stages[i]["terms"]:
                out["loss_heatmap"] = loss[j]
            if stages[i]["with_metrics"]:
                preds = stages[i]["preds"]
                with torch.no_grad():
                    rows = torch.arange(logits.shape[1], device=logits.device)
                    center_prob = torch.sigmoid(preds["heatmap_logits"].float())[rows, row, col]
                    out["heatmap_center_prob"] = masked_mean(center_prob, valid).detach()
                    if "position" in preds:
                        error = (preds["position"].float() - target_pos).norm(dim=-1)
                        out["pos_error"] = masked_mean(error, valid).detach()

    def _check_readout(self, stage: dict, batch: Mapping, cache: dict) -> bool:
        """Whether the stage has a read-out term (``READOUT_TERMS``); checks its inputs (named errors)."""
        preds, terms, where = stage["preds"], stage["terms"], stage["where"]
        wanted = [t for t in terms if t in READOUT_TERMS]
        if not wanted:
            return False
        for key in ("position", "heatmap_logits"):
            if key not in preds:
                raise KeyError(f"{where} has no {key!r}, needed by the read-out term(s) {wanted}")
        if "camera_position" not in batch:
            raise KeyError(f"batch has no 'camera_position', needed by the read-out term(s) {wanted}")
        position, logits = preds["position"], preds["heatmap_logits"]
        if position.dim() != 2 or position.shape[-1] != 2:
            raise ValueError(f"{where}['position'] must be [B,2]; got {tuple(position.shape)}")
        if logits.dim() != 3:
            raise ValueError(f"heatmap_logits must be [B,H,W]; got {tuple(logits.shape)}")
        if "has_pose" not in cache:
            cache["has_pose"] = _flag(batch, "has_pose", position)
        return True

    def _readout_terms(self, stages, group, batch, cache, found) -> None:
        needs = set().union(*(stages[i]["terms"] for i in group))
        target = batch["camera_position"]
        valid = cache["has_pose"]
        values: dict[str, Tensor] = {}
        if needs & {"loss_position_l1", "loss_position_smooth_l1"}:
            position = _stack([stages[i]["preds"]["position"] for i in group])  # [L,B,2]
            target_pos = target.to(position.device, torch.float32)
            if "loss_position_l1" in needs:
                values["loss_position_l1"] = position_l1_loss_layers(position, target_pos, valid)
            if "loss_position_smooth_l1" in needs:
                values["loss_position_smooth_l1"] = position_smooth_l1_loss_layers(
                    position, target_pos, valid, self.position_smooth_l1_beta)
        if "loss_heatmap_ce" in needs:
            logits = _stack([stages[i]["preds"]["heatmap_logits"] for i in group])  # [L,B,P,P]
            values["loss_heatmap_ce"] = heatmap_cross_entropy_layers(
                logits, target.to(logits.device, torch.float32), valid)
        for j, i in enumerate(group):
            for term, value in values.items():
                if term in stages[i]["terms"]:
                    found[i][term] = value[j]

    def _rotation_terms(self, stages, group, batch, cache, found) -> None:
        # float32 (the official pose matrices are float32 without autocast); under autocast the product
        # below is bf16, as officially
        pred = _stack([stages[i]["preds"]["rotation_matrix"] for i in group]).float()  # [L,B,3,3]
        cos = rotation_cosine(pred, batch["rotation"].to(pred.device, pred.dtype))  # [L,B]
        valid = cache["has_rotation"]
        needs_loss = any("loss_rotation" in stages[i]["terms"] for i in group)
        if needs_loss:
            per_sample = (1.0 - cos) if self.smooth_rotation else torch.acos(cos)
            loss = masked_mean_layers(per_sample, valid)
        for j, i in enumerate(group):
            out = found[i]
            if "loss_rotation" in stages[i]["terms"]:
                out["loss_rotation"] = loss[j]
            if stages[i]["with_metrics"]:
                with torch.no_grad():
                    out["rotation_error_deg"] = masked_mean(torch.rad2deg(torch.acos(cos[j])), valid).detach()


def _flag(batch: Mapping, key: str, like: Tensor) -> Tensor | None:
    """Boolean per-sample flag from the batch ([B]), or None (all valid) when the batch has none."""
    flag = batch.get(key)
    if flag is None:
        return None
    flag = torch.as_tensor(flag, device=like.device).bool().reshape(-1)
    if flag.shape[0] != like.shape[0]:
        raise ValueError(f"batch[{key!r}] has {flag.shape[0]} entries for a batch of {like.shape[0]}")
    return flag


# Entries of one stage, in the order the official per-stage computation produces them.
_ENTRY_ORDER: tuple[str, ...] = (
    "loss_bbox", "loss_giou", "bbox_iou", "bbox_giou", "bbox_center_l1", "bbox_size_l1", "bbox_pred_w_mean",
    "bbox_pred_h_mean", "bbox_tgt_w_mean", "bbox_tgt_h_mean", "loss_class", "loss_mask_bce", "loss_mask_dice",
    "mask_iou", "loss_heatmap", "heatmap_center_prob", "pos_error", "loss_rotation", "rotation_error_deg",
    *READOUT_TERMS,
)


def _groups(stages: Sequence[dict], flag: str, tensors) -> list[list[int]]:
    """Indices of the stages with ``flag`` set, grouped by the shapes / dtypes / devices of ``tensors(stage)``
    (stages in a group can be stacked); in stage order. One group in practice."""
    groups: dict[tuple, list[int]] = {}
    for i, stage in enumerate(stages):
        if stage[flag]:
            key = tuple((tuple(t.shape), t.dtype, t.device) for t in tensors(stage))
            groups.setdefault(key, []).append(i)
    return list(groups.values())


def _stack(tensors: Sequence[Tensor]) -> Tensor:
    """Stack on a new leading layer axis (a view for a single stage)."""
    return tensors[0].unsqueeze(0) if len(tensors) == 1 else torch.stack(list(tensors))
