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

The stages (final outputs and supervised layers) are computed together: each term stacks the stages'
tensors on a layer axis and reduces per layer, so every stage gets the value it would get alone (equal
here to float rounding; ``tests/test_train_step_equivalence.py`` checks it against the former per-stage
loop, kept in ``benchmarks/bench_train_step.py``) with one set of ops instead of one per stage.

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
    dice_loss_layers,
    heatmap_focal_loss_layers,
    masked_mean,
    masked_mean_layers,
    resize_target_mask,
    rotation_cosine,
    sanitize_class_logits,
    sanitize_pred_boxes,
    sigmoid_focal_loss,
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

    # ------------------------------------------------------------------ all stages at once
    # The final outputs and every supervised intermediate layer ("stages") are checked one by one, in the
    # order the official criterion visits them (so a malformed input raises the same error), then each
    # term is computed once for all the stages that share its input shapes: the stage tensors are stacked
    # on a leading layer axis L and every reduction keeps that axis, so each stage's value is the same
    # number it would be alone (to float rounding) with a few large ops instead of one set per stage.

    def _check_stage(self, stage: dict, batch: Mapping, cache: dict) -> None:
        """Validate one stage's inputs (raising what the per-stage computation would) and record what it needs."""
        preds, terms, with_metrics, where = stage["preds"], stage["terms"], stage["with_metrics"], stage["where"]
        grounding = [t for t in terms if TERM_GROUPS[t] == "grounding"]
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
        # every stage's entries in the order the per-stage computation produced them
        return [{k: f[k] for k in _ENTRY_ORDER if k in f} for f in found]

    def _box_terms(self, stages, group, target_box, found, matched) -> None:
        boxes_raw = _stack([stages[i]["preds"]["pred_boxes"] for i in group])  # [L,B,Q,4]
        logits_raw = _stack([stages[i]["preds"]["class_logits"] for i in group])  # [L,B,Q,1]
        n_layers, b, q = boxes_raw.shape[:3]
        index = self.matcher(boxes_raw.flatten(0, 1), logits_raw.flatten(0, 1),
                             target_box.repeat(n_layers, 1)).view(n_layers, b)
        num_boxes = max(b, 1)
        pred = sanitize_pred_boxes(boxes_raw.float())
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
            logits = sanitize_class_logits(logits_raw.float())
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
        logits = logits.float()  # [L,B,h,w]; losses in float32, also under bf16 autocast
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

    def _rotation_terms(self, stages, group, batch, cache, found) -> None:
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

    # ------------------------------------------------------------------ whole objective
    def forward(self, outputs: Mapping, batch: Mapping) -> dict[str, Tensor]:
        if "target_box" not in batch:
            raise KeyError("batch has no 'target_box'")
        reference = outputs.get("pred_boxes")
        device = reference.device if isinstance(reference, Tensor) else batch["target_box"].device
        cache = {
            "target_box": validate_target_boxes(batch["target_box"].to(device, torch.float32)),
            "masks": {},
        }
        stages = [{"preds": outputs, "terms": self.active_terms, "with_metrics": True, "where": "outputs",
                   "layer": None}]
        if self.use_deep_supervision and self.layer_weights:
            for index, aux in enumerate(outputs.get("aux_outputs") or ()):
                if "layer" not in aux:
                    raise KeyError(f"outputs['aux_outputs'][{index}] has no 'layer' key")
                layer = int(aux["layer"])
                if layer not in self.layer_weights:
                    continue
                stages.append({"preds": aux, "terms": self.layer_terms(layer), "with_metrics": False,
                               "where": f"outputs['aux_outputs'][{index}] (layer {layer})", "layer": layer})
        found = self._stages(stages, batch, cache)
        losses = found[0]
        if self.is_active("loss_contrastive") and "contrastive_loss" in outputs:
            losses["loss_contrastive"] = outputs["contrastive_loss"]
        for stage, values in zip(stages[1:], found[1:]):
            layer = stage["layer"]
            weight = self.layer_weights[layer]
            for term, value in values.items():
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


# Entries of one stage, in the order the official per-stage computation produces them.
_ENTRY_ORDER: tuple[str, ...] = (
    "loss_bbox", "loss_giou", "bbox_iou", "bbox_giou", "bbox_center_l1", "bbox_size_l1", "bbox_pred_w_mean",
    "bbox_pred_h_mean", "bbox_tgt_w_mean", "bbox_tgt_h_mean", "loss_class", "loss_mask_bce", "loss_mask_dice",
    "mask_iou", "loss_heatmap", "heatmap_center_prob", "pos_error", "loss_rotation", "rotation_error_deg",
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
