"""GAGeoCriterion: the paper's training objective, term for term as the official ``DETRCriterion`` computes it.

Terms (``research/datasets_metrics.md`` §1.7, ``research/gageo_official.md`` §7): box L1 and GIoU on the
Hungarian-matched query, sigmoid focal objectness, mask BCE and Dice on the matched query's mask, the
CornerNet focal loss (log1p-damped) on the position logit map, 1 - cos of the geodesic rotation angle, and
the MoCo contrastive loss the network already computed. Deep supervision repeats the box / class / mask
terms at each supervised layer (re-matched per layer), plus the heatmap and rotation terms at every
supervised layer but the last, each scaled by the layer weight w_l. A term whose weight is 0 or whose
group is switched off is neither computed nor returned, so the four loss-ablation rows of the paper are
four constructor settings. Samples without pose ground truth (``has_pose`` / ``has_rotation`` False) add
nothing to the pose terms, whose values stay connected to the graph.

Inputs: the network output dict (``pred_boxes`` [B,Q,4] normalised cxcywh, ``class_logits`` [B,Q,1],
``mask_logits`` [B,Q,h,w], ``heatmap_logits`` [B,P,P], ``position`` [B,2], ``rotation_matrix`` [B,3,3],
optional ``contrastive_loss`` and ``aux_outputs`` = list of per-layer dicts with an int ``layer``) and the
batch (``gageo.data.schema``: ``target_box``, ``target_mask`` [B,1,H,W] of any size, ``camera_position``,
``rotation``, ``has_pose``, ``has_rotation``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gageo.losses.functional import (
    box_cxcywh_to_xyxy,
    box_iou_and_giou,
    dice_loss,
    heatmap_focal_loss,
    masked_mean,
    resize_target_mask,
    rotation_cosine,
    sanitize_class_logits,
    sanitize_pred_boxes,
    sigmoid_focal_loss_sum,
    validate_target_boxes,
)
from gageo.losses.matcher import HungarianMatcher

# Term name -> group switch that governs it (besides its weight).
TERM_GROUPS: dict[str, str] = {
    "loss_bbox": "grounding",
    "loss_giou": "grounding",
    "loss_class": "grounding",
    "loss_mask_bce": "grounding",
    "loss_mask_dice": "grounding",
    "loss_heatmap": "pose",
    "loss_rotation": "pose",
    "loss_contrastive": "contrastive",
}
TERMS: tuple[str, ...] = tuple(TERM_GROUPS)
POSE_TERMS: tuple[str, ...] = ("loss_heatmap", "loss_rotation")
# Metric entries of the final predictions (no gradient), official names.
METRIC_KEYS: tuple[str, ...] = (
    "bbox_iou", "bbox_giou", "bbox_center_l1", "bbox_size_l1", "bbox_pred_w_mean", "bbox_pred_h_mean",
    "bbox_tgt_w_mean", "bbox_tgt_h_mean", "mask_iou", "heatmap_center_prob", "pos_error", "rotation_error_deg",
)


def _as_layer_weights(layers: Sequence[int], weights: Sequence[float] | Mapping[int, float]) -> dict[int, float]:
    layers = [int(layer) for layer in layers]
    if isinstance(weights, Mapping):
        table = {int(k): float(v) for k, v in weights.items()}
        missing = [layer for layer in layers if layer not in table]
        if missing:
            raise ValueError(f"supervision_weights has no weight for layer(s) {missing}; got {table}")
        return {layer: table[layer] for layer in layers}
    weights = [float(w) for w in weights]
    if layers and len(weights) != len(layers):
        raise ValueError(
            f"supervision_weights {weights} must have one weight per supervision layer {layers} "
            "(or be a mapping layer -> weight)"
        )
    return dict(zip(layers, weights))


class GAGeoCriterion(nn.Module):
    """The official GAGeo loss with per-term weights and group switches.

    ``forward(outputs, batch) -> dict[str, Tensor]`` with ``loss`` (weighted total), every computed term
    under its official name (unweighted: ``loss_bbox``, ``loss_giou``, ``loss_class``, ``loss_mask_bce``,
    ``loss_mask_dice``, ``loss_heatmap``, ``loss_rotation``, ``loss_contrastive``), the deep-supervision
    terms ``inter_{l}_loss_*`` (already multiplied by the layer weight w_l) and the detached metric
    entries of the final predictions (``METRIC_KEYS``). ``weighted_terms`` gives each term's contribution
    to ``loss``.

    Switches: ``use_deep_supervision`` (row b of the ablation), ``use_contrastive_loss`` (row c),
    ``use_rot_pos_supervision`` (row d: heatmap + rotation), ``use_heatmap_loss`` (heatmap within d).
    The layers that are supervised are ``supervision_layers`` (a layer absent from the outputs is
    skipped); pose terms are applied at every supervised layer except the last one, as in the official
    code, whose last supervised layer has no pose heads.
    """

    def __init__(
        self,
        weight_bbox: float = 5.0,
        weight_giou: float = 2.0,
        weight_class: float = 2.0,
        weight_mask_bce: float = 2.0,
        weight_mask_dice: float = 5.0,
        weight_heatmap: float = 0.1,
        weight_rotation: float = 0.1,
        weight_contrastive: float = 0.1,
        use_deep_supervision: bool = True,
        use_contrastive_loss: bool = True,
        use_rot_pos_supervision: bool = True,
        use_heatmap_loss: bool = True,
        supervision_layers: Sequence[int] = (4, 11, 17),
        supervision_weights: Sequence[float] | Mapping[int, float] = (0.1, 0.3, 0.6),
        matcher_cost_class: float = 1.0,
        matcher_cost_bbox: float = 5.0,
        matcher_cost_giou: float = 2.0,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        heatmap_sigma: float = 0.05,
        heatmap_focal_alpha: float = 2.0,
        heatmap_focal_beta: float = 4.0,
        dice_smooth: float = 1.0,
        smooth_rotation: bool = True,
    ):
        super().__init__()
        self.weights: dict[str, float] = {
            "loss_bbox": float(weight_bbox),
            "loss_giou": float(weight_giou),
            "loss_class": float(weight_class),
            "loss_mask_bce": float(weight_mask_bce),
            "loss_mask_dice": float(weight_mask_dice),
            "loss_heatmap": float(weight_heatmap),
            "loss_rotation": float(weight_rotation),
            "loss_contrastive": float(weight_contrastive),
        }
        negative = {k: v for k, v in self.weights.items() if v < 0}
        if negative:
            raise ValueError(f"loss weights must be >= 0; got {negative}")
        self.use_deep_supervision = bool(use_deep_supervision)
        self.use_contrastive_loss = bool(use_contrastive_loss)
        self.use_rot_pos_supervision = bool(use_rot_pos_supervision)
        self.use_heatmap_loss = bool(use_heatmap_loss)
        self.layer_weights = _as_layer_weights(supervision_layers, supervision_weights)
        # The last supervised layer has no pose heads in the network (official rule).
        ordered = sorted(self.layer_weights)
        self.pose_layers = frozenset(ordered[:-1])
        self.matcher = HungarianMatcher(matcher_cost_class, matcher_cost_bbox, matcher_cost_giou)
        self.focal_alpha = float(focal_alpha)
        self.focal_gamma = float(focal_gamma)
        self.heatmap_sigma = float(heatmap_sigma)
        self.heatmap_focal_alpha = float(heatmap_focal_alpha)
        self.heatmap_focal_beta = float(heatmap_focal_beta)
        self.dice_smooth = float(dice_smooth)
        self.smooth_rotation = bool(smooth_rotation)

    # ------------------------------------------------------------------ which terms run
    def is_active(self, term: str) -> bool:
        """Whether the final-stage ``term`` is computed (its weight > 0 and its group switched on)."""
        if self.weights[term] <= 0:
            return False
        if term == "loss_heatmap":
            return self.use_rot_pos_supervision and self.use_heatmap_loss
        if term == "loss_rotation":
            return self.use_rot_pos_supervision
        if term == "loss_contrastive":
            return self.use_contrastive_loss
        return True

    @property
    def active_terms(self) -> tuple[str, ...]:
        """The final-stage terms this criterion computes."""
        return tuple(t for t in TERMS if self.is_active(t))

    @property
    def supervised_layers(self) -> tuple[int, ...]:
        """Layers with deep supervision (empty when it is switched off)."""
        return tuple(sorted(self.layer_weights)) if self.use_deep_supervision else ()

    def layer_terms(self, layer: int) -> tuple[str, ...]:
        """The terms computed at supervised ``layer`` (present in the outputs)."""
        terms = [t for t in self.active_terms if TERM_GROUPS[t] == "grounding"]
        if layer in self.pose_layers:
            terms += [t for t in POSE_TERMS if self.is_active(t)]
        return tuple(terms)

    def expected_keys(self, layers: Sequence[int] | None = None) -> set[str]:
        """Loss keys ``forward`` returns when the outputs carry ``layers`` (default: all supervised) and,
        for ``loss_contrastive``, the network's ``contrastive_loss``."""
        keys = {"loss", *self.active_terms}
        for layer in self.supervised_layers if layers is None else layers:
            if layer in self.layer_weights and self.use_deep_supervision:
                keys |= {f"inter_{layer}_{t}" for t in self.layer_terms(layer)}
        return keys

    def extra_repr(self) -> str:
        weights = ", ".join(f"{t[5:]}={self.weights[t]:g}" for t in self.active_terms)
        layers = ", ".join(f"{k}:{v:g}" for k, v in self.layer_weights.items()) if self.supervised_layers else "off"
        return f"terms=({weights}), deep_supervision=({layers})"

    @property
    def uses_contrastive(self) -> bool:
        """Whether the training loop should pass the contrastive masks to the network."""
        return self.is_active("loss_contrastive")

    # ------------------------------------------------------------------ one stage
    def _stage(
        self,
        preds: Mapping[str, Tensor],
        batch: Mapping,
        terms: Sequence[str],
        cache: dict,
        with_metrics: bool,
        where: str,
    ) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        grounding = [t for t in terms if TERM_GROUPS[t] == "grounding"]
        needs_match = bool(grounding) or with_metrics
        if needs_match:
            for key in ("pred_boxes", "class_logits"):
                if key not in preds:
                    raise KeyError(f"{where} has no {key!r}, needed by the box / class / mask terms")
            target_box = cache["target_box"]
            matched = self.matcher(preds["pred_boxes"], preds["class_logits"], target_box)
            rows = torch.arange(matched.shape[0], device=matched.device)
            boxes = sanitize_pred_boxes(preds["pred_boxes"].float())[rows, matched]
            num_boxes = max(boxes.shape[0], 1)
            boxes_xyxy, target_xyxy = box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(target_box)
            if "loss_bbox" in terms:
                out["loss_bbox"] = F.l1_loss(boxes, target_box, reduction="none").sum() / num_boxes
            if "loss_giou" in terms or with_metrics:
                iou, giou = box_iou_and_giou(boxes_xyxy, target_xyxy)
                if "loss_giou" in terms:
                    out["loss_giou"] = (1 - giou).sum() / num_boxes
            if with_metrics:
                with torch.no_grad():
                    out["bbox_iou"] = iou.mean().detach()
                    out["bbox_giou"] = giou.mean().detach()
                    out["bbox_center_l1"] = (boxes[:, :2] - target_box[:, :2]).abs().sum(-1).mean().detach()
                    out["bbox_size_l1"] = (boxes[:, 2:] - target_box[:, 2:]).abs().sum(-1).mean().detach()
                    out["bbox_pred_w_mean"] = boxes[:, 2].mean().detach()
                    out["bbox_pred_h_mean"] = boxes[:, 3].mean().detach()
                    out["bbox_tgt_w_mean"] = target_box[:, 2].mean().detach()
                    out["bbox_tgt_h_mean"] = target_box[:, 3].mean().detach()
            if "loss_class" in terms:
                logits = sanitize_class_logits(preds["class_logits"].float())
                labels = torch.zeros_like(logits)
                labels[rows, matched] = 1.0
                out["loss_class"] = sigmoid_focal_loss_sum(
                    logits.flatten(0, 1), labels.flatten(0, 1), self.focal_alpha, self.focal_gamma
                ) / num_boxes
            wants_mask = "loss_mask_bce" in terms or "loss_mask_dice" in terms
            if (wants_mask or with_metrics) and "mask_logits" in preds:
                self._masks(preds["mask_logits"], rows, matched, terms, cache, with_metrics, out, where)
            elif wants_mask:
                raise KeyError(f"{where} has no 'mask_logits', needed by the mask terms")
        if "loss_heatmap" in terms or (with_metrics and "heatmap_logits" in preds and "camera_position" in batch):
            self._heatmap(preds, batch, terms, with_metrics, out, where)
        if "loss_rotation" in terms or (with_metrics and "rotation_matrix" in preds and "rotation" in batch):
            self._rotation(preds, batch, terms, with_metrics, out, where)
        return out

    def _masks(self, mask_logits, rows, matched, terms, cache, with_metrics, out, where) -> None:
        if mask_logits.dim() != 4:
            raise ValueError(f"{where}['mask_logits'] must be [B,Q,H,W]; got {tuple(mask_logits.shape)}")
        logits = mask_logits[rows, matched].float()  # losses in float32, also under bf16 autocast
        size = tuple(logits.shape[-2:])
        if size not in cache["masks"]:
            if "target_mask" not in cache["batch"]:
                raise KeyError("batch has no 'target_mask', needed by the mask terms")
            cache["masks"][size] = resize_target_mask(cache["batch"]["target_mask"].to(logits.device), size)
        target = cache["masks"][size]
        prob = logits.sigmoid()
        if "loss_mask_bce" in terms:
            out["loss_mask_bce"] = F.binary_cross_entropy_with_logits(logits, target, reduction="mean")
        if "loss_mask_dice" in terms:
            out["loss_mask_dice"] = dice_loss(prob, target, self.dice_smooth)
        if with_metrics:
            with torch.no_grad():
                pred = (prob > 0.5).float()
                inter = (pred * target).sum(dim=(-2, -1))
                union = pred.sum(dim=(-2, -1)) + target.sum(dim=(-2, -1)) - inter
                out["mask_iou"] = (inter / (union + 1e-8)).mean().detach()

    def _heatmap(self, preds, batch, terms, with_metrics, out, where) -> None:
        if "heatmap_logits" not in preds:
            raise KeyError(f"{where} has no 'heatmap_logits', needed by the heatmap term")
        if "camera_position" not in batch:
            raise KeyError("batch has no 'camera_position', needed by the heatmap term")
        logits = preds["heatmap_logits"]
        target_pos = batch["camera_position"].to(logits.device, torch.float32)
        valid = _flag(batch, "has_pose", logits)
        loss, _, row, col = heatmap_focal_loss(
            logits, target_pos, valid, self.heatmap_sigma, self.heatmap_focal_alpha, self.heatmap_focal_beta
        )
        if "loss_heatmap" in terms:
            out["loss_heatmap"] = loss
        if with_metrics:
            with torch.no_grad():
                rows = torch.arange(logits.shape[0], device=logits.device)
                center_prob = torch.sigmoid(logits.float())[rows, row, col]
                out["heatmap_center_prob"] = masked_mean(center_prob, valid).detach()
                if "position" in preds:
                    error = (preds["position"].float() - target_pos).norm(dim=-1)
                    out["pos_error"] = masked_mean(error, valid).detach()

    def _rotation(self, preds, batch, terms, with_metrics, out, where) -> None:
        if "rotation_matrix" not in preds:
            raise KeyError(f"{where} has no 'rotation_matrix', needed by the rotation term")
        if "rotation" not in batch:
            raise KeyError("batch has no 'rotation', needed by the rotation term")
        pred = preds["rotation_matrix"].float()
        cos = rotation_cosine(pred, batch["rotation"].to(pred.device, pred.dtype))
        valid = _flag(batch, "has_rotation", pred)
        if "loss_rotation" in terms:
            per_sample = (1.0 - cos) if self.smooth_rotation else torch.acos(cos)
            out["loss_rotation"] = masked_mean(per_sample, valid)
        if with_metrics:
            with torch.no_grad():
                out["rotation_error_deg"] = masked_mean(torch.rad2deg(torch.acos(cos)), valid).detach()

    # ------------------------------------------------------------------ whole objective
    def forward(self, outputs: Mapping, batch: Mapping) -> dict[str, Tensor]:
        if "target_box" not in batch:
            raise KeyError("batch has no 'target_box'")
        reference = outputs.get("pred_boxes")
        device = reference.device if isinstance(reference, Tensor) else batch["target_box"].device
        cache = {
            "batch": batch,
            "target_box": validate_target_boxes(batch["target_box"].to(device, torch.float32)),
            "masks": {},
        }
        losses = self._stage(outputs, batch, self.active_terms, cache, with_metrics=True, where="outputs")
        if self.is_active("loss_contrastive") and "contrastive_loss" in outputs:
            losses["loss_contrastive"] = outputs["contrastive_loss"]
        if self.use_deep_supervision and self.layer_weights:
            for index, aux in enumerate(outputs.get("aux_outputs") or ()):
                if "layer" not in aux:
                    raise KeyError(f"outputs['aux_outputs'][{index}] has no 'layer' key")
                layer = int(aux["layer"])
                if layer not in self.layer_weights:
                    continue
                terms = self.layer_terms(layer)
                stage = self._stage(aux, batch, terms, cache, with_metrics=False,
                                    where=f"outputs['aux_outputs'][{index}] (layer {layer})")
                weight = self.layer_weights[layer]
                for term, value in stage.items():
                    losses[f"inter_{layer}_{term}"] = weight * value
        losses["loss"] = self.total(losses, device)
        return losses

    @staticmethod
    def term_of(key: str) -> str | None:
        """The term name of a loss key (``inter_4_loss_bbox`` -> ``loss_bbox``); None for non-loss keys."""
        if key in TERM_GROUPS:
            return key
        if key.startswith("inter_"):
            term = key.split("_", 2)[-1]
            return term if term in TERM_GROUPS else None
        return None

    def weighted_terms(self, losses: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Each term's contribution to ``loss`` (lambda_term * value; inter values already carry w_l)."""
        return {
            key: self.weights[term] * value
            for key, value in losses.items()
            if (term := self.term_of(key)) is not None
        }

    def total(self, losses: Mapping[str, Tensor], device: torch.device | None = None) -> Tensor:
        """Weighted total: sum lambda * final + sum_l lambda_type * (w_l * L_l)."""
        parts = list(self.weighted_terms(losses).values())
        if not parts:
            return torch.zeros((), device=device)
        return torch.stack([p.float() for p in parts]).sum()


def _flag(batch: Mapping, key: str, like: Tensor) -> Tensor | None:
    """Boolean per-sample flag from the batch ([B]), or None (all valid) when the batch has none."""
    flag = batch.get(key)
    if flag is None:
        return None
    flag = torch.as_tensor(flag, device=like.device).bool().reshape(-1)
    if flag.shape[0] != like.shape[0]:
        raise ValueError(f"batch[{key!r}] has {flag.shape[0]} entries for a batch of {like.shape[0]}")
    return flag
