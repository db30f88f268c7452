"""GAGeoCriterion: the paper's training objective, term for term as the official ``DETRCriterion`` computes it.

Terms (``research/datasets_metrics.md`` §1.7, ``research/gageo_official.md`` §7): box L1 and GIoU on the
Hungarian-matched query, sigmoid focal objectness, mask BCE and Dice on the matched query's mask, the
CornerNet focal loss (log1p-damped) on the position logit map, 1 - cos of the geodesic rotation angle, and
the MoCo contrastive loss the network already computed. As DETR's criterion, it takes the list of terms
to compute and a weight per term; a term not listed (or weighted 0) is neither computed nor returned, so
the paper's loss-ablation rows are lists. Deep supervision repeats the box / class / mask terms at each
supervised layer the network returned (``aux_outputs``; re-matched per layer), plus the heatmap and
rotation terms at every supervised layer but the last (the network builds no pose heads there), each
scaled by that layer's weight w_l. Which layers are supervised is the network's setting
(``supervision_layers``) alone. Samples without pose ground truth (``has_pose`` / ``has_rotation`` False)
add nothing to the pose terms, whose values stay connected to the graph.

Target-free samples (``has_target`` False, ``gageo.data.presence``; a departure from the paper, off in its
recipe): every term but the objectness is computed over the samples that show their target only, exactly as
for a batch of those alone (the Hungarian matcher runs on them only, and ``num_boxes`` is their count, as the
official normalisation by the number of boxes is), and the objectness term adds, at every stage, the sigmoid
focal loss of a target-free sample's queries against all-zero labels, divided by the same count. A batch
without target-free samples takes the unchanged path (the same numbers, bit for bit). A batch of target-free
samples only has the objectness term alone; the other terms are zeros connected to the graph (no gradient).

Inputs: the network outputs (``gageo.models.io.NetOutputs``) and the batch (``gageo.data.schema``:
``target_box``, ``target_mask`` [B,1,H,W] of any size, ``camera_position``, ``rotation``, ``has_pose``,
``has_rotation``, optional ``has_target``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from gageo.losses.functional import sanitize_class_logits, sigmoid_focal_loss, validate_target_boxes
from gageo.losses.matcher import HungarianMatcher
from gageo.losses.stages import GROUNDING_TERMS, POSE_TERMS, READOUT_TERMS, StagedTerms

__all__ = ["ALL_TERMS", "DEFAULT_WEIGHTS", "GROUNDING_TERMS", "METRIC_KEYS", "POSE_TERMS", "READOUT_TERMS",
           "READOUT_WEIGHTS", "TERMS", "GAGeoCriterion"]

# the official terms (the default: the paper's full objective)
TERMS: tuple[str, ...] = (*GROUNDING_TERMS, *POSE_TERMS, "loss_contrastive")
# every term a criterion may list: the official ones, then the camera read-out options (conf/camera_readout)
ALL_TERMS: tuple[str, ...] = (*TERMS, *READOUT_TERMS)
# The official configs/default.yaml weights.
DEFAULT_WEIGHTS: dict[str, float] = {
    "loss_bbox": 5.0, "loss_giou": 2.0, "loss_class": 2.0, "loss_mask_bce": 2.0, "loss_mask_dice": 5.0,
    "loss_heatmap": 0.1, "loss_rotation": 0.1, "loss_contrastive": 0.1,
}
# The read-out options' weights when a criterion lists one without giving its weight (this project's
# choice, not the paper's; conf/camera_readout sets them explicitly).
READOUT_WEIGHTS: dict[str, float] = {"loss_position_l1": 1.0, "loss_position_smooth_l1": 1.0, "loss_heatmap_ce": 0.1}
# Metric entries of the final predictions (no gradient), official names.
METRIC_KEYS: tuple[str, ...] = (
    "bbox_iou", "bbox_giou", "bbox_center_l1", "bbox_size_l1", "bbox_pred_w_mean", "bbox_pred_h_mean",
    "bbox_tgt_w_mean", "bbox_tgt_h_mean", "mask_iou", "heatmap_center_prob", "pos_error", "rotation_error_deg",
)


class GAGeoCriterion(StagedTerms):
    """The official GAGeo loss: a list of terms, a weight per term and a weight per supervised layer.

    ``forward(outputs, batch) -> dict[str, Tensor]`` with ``loss`` (weighted total), every computed term
    under its official name (unweighted: ``loss_bbox``, ``loss_giou``, ``loss_class``, ``loss_mask_bce``,
    ``loss_mask_dice``, ``loss_heatmap``, ``loss_rotation``, ``loss_contrastive``), the deep-supervision
    terms ``inter_{l}_loss_*`` (already multiplied by the layer weight w_l) and the detached metric
    entries of the final predictions (``METRIC_KEYS``). ``weighted_terms`` gives each term's contribution
    to ``loss``.

    Args:
        terms: the terms to compute (names of ``ALL_TERMS``; default ``TERMS``, the paper's full objective).
        weights: term -> weight, over ``DEFAULT_WEIGHTS`` (the official values) and, for a listed read-out
            term, ``READOUT_WEIGHTS``.
        supervision_weights: one weight per supervised layer of the network, in increasing layer order
            (tied to its layers by ``bind_network``, which the LitModule calls), or a mapping layer ->
            weight (a layer of the mapping absent from the outputs is skipped).
        matcher_cost_class / _bbox / _giou, focal_alpha / focal_gamma, heatmap_sigma /
        heatmap_focal_alpha / heatmap_focal_beta, dice_smooth, smooth_rotation (1 - cos; False: the angle):
            the terms' settings (official defaults).
        position_smooth_l1_beta: the smooth-L1 read-out term's beta, in normalised position units.

    The read-out terms (``READOUT_TERMS``, ``conf/camera_readout``) take the official heatmap term's place
    when listed instead of it: ``loss_position_l1`` / ``loss_position_smooth_l1`` on the network's
    ``position`` read-out, ``loss_heatmap_ce`` the spatial-softmax cross-entropy of the position logit
    map on the target cell.
    """

    def __init__(
        self,
        terms: Sequence[str] = TERMS,
        weights: Mapping[str, float] | None = None,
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
        position_smooth_l1_beta: float = 0.05,
    ):
        super().__init__()
        unknown = sorted({*terms, *(weights or {})} - set(ALL_TERMS))
        if unknown:
            raise ValueError(f"unknown loss term(s) {unknown}; the terms are {list(ALL_TERMS)}")
        readout = {t: w for t, w in READOUT_WEIGHTS.items() if t in set(terms)}
        self.weights: dict[str, float] = {
            k: float(v) for k, v in {**DEFAULT_WEIGHTS, **readout, **(weights or {})}.items()}
        negative = {k: v for k, v in self.weights.items() if v < 0}
        if negative:
            raise ValueError(f"loss weights must be >= 0; got {negative}")
        self.terms: tuple[str, ...] = tuple(t for t in ALL_TERMS if t in set(terms))
        if isinstance(supervision_weights, Mapping):
            self.supervision_weights: tuple[float, ...] | dict[int, float] = {
                int(k): float(v) for k, v in supervision_weights.items()}
        else:
            self.supervision_weights = tuple(float(w) for w in supervision_weights)
        self.matcher = HungarianMatcher(matcher_cost_class, matcher_cost_bbox, matcher_cost_giou)
        self.focal_alpha = float(focal_alpha)
        self.focal_gamma = float(focal_gamma)
        self.heatmap_sigma = float(heatmap_sigma)
        self.heatmap_focal_alpha = float(heatmap_focal_alpha)
        self.heatmap_focal_beta = float(heatmap_focal_beta)
        self.dice_smooth = float(dice_smooth)
        self.smooth_rotation = bool(smooth_rotation)
        if not position_smooth_l1_beta > 0:
            raise ValueError(f"position_smooth_l1_beta must be > 0; got {position_smooth_l1_beta}")
        self.position_smooth_l1_beta = float(position_smooth_l1_beta)

    # ------------------------------------------------------------------ which terms run
    def is_active(self, term: str) -> bool:
        """Whether ``term`` is computed: listed in ``terms`` with a weight > 0."""
        return term in self.terms and self.weights[term] > 0

    @property
    def active_terms(self) -> tuple[str, ...]:
        """The final-stage terms this criterion computes."""
        return tuple(t for t in ALL_TERMS if self.is_active(t))

    @property
    def uses_contrastive(self) -> bool:
        """Whether the training loop should pass the contrastive masks to the network."""
        return self.is_active("loss_contrastive")

    def layer_weights_for(self, layers: Sequence[int]) -> dict[int, float]:
        """Layer -> weight w_l of the supervised ``layers`` (increasing) the network returns."""
        layers = [int(layer) for layer in layers]
        table = self.supervision_weights
        if isinstance(table, dict):
            missing = [layer for layer in layers if layer not in table]
            if missing:
                raise ValueError(f"supervision_weights has no weight for layer(s) {missing}; got {table}")
            return {layer: table[layer] for layer in layers}
        if len(table) != len(layers):
            raise ValueError(
                f"supervision_weights {list(table)} must have one weight per supervised layer of the network "
                f"{layers} (model.net.settings.supervision_layers; or be a mapping layer -> weight)")
        return dict(zip(layers, table))

    def layer_terms(self, pose: bool) -> tuple[str, ...]:
        """The terms computed at a supervised layer (``pose``: a layer with pose heads, i.e. not the last)."""
        return tuple(t for t in self.active_terms
                     if t in GROUNDING_TERMS or (pose and (t in POSE_TERMS or t in READOUT_TERMS)))

    def bind_network(self, net: Any) -> None:
        """Tie a list of ``supervision_weights`` to the network's supervised layers (layer -> weight from
        now on), raising now, naming both settings, if their counts differ."""
        layers = getattr(net, "supervision_layers", None)
        if layers:
            self.supervision_weights = self.layer_weights_for(sorted(int(x) for x in layers))

    def pose_supervised(self, layer: int, layers: Sequence[int]) -> bool:
        """Whether supervised ``layer`` has pose terms: every supervised layer but the last (the network
        builds no pose heads there). The last is the table's last layer when the weights are per layer
        (present in the outputs or not, as officially), else the last of ``layers``."""
        table = self.supervision_weights
        return layer != max(table if isinstance(table, dict) and table else layers)

    def expected_keys(self, layers: Sequence[int] = ()) -> set[str]:
        """Loss keys ``forward`` returns when the outputs carry supervised ``layers`` and, for
        ``loss_contrastive``, the network's ``contrastive_loss``."""
        keys = {"loss", *self.active_terms}
        ordered = sorted(int(layer) for layer in layers)
        for layer in ordered:
            keys |= {f"inter_{layer}_{t}" for t in self.layer_terms(pose=self.pose_supervised(layer, ordered))}
        return keys

    def extra_repr(self) -> str:
        weights = ", ".join(f"{t[5:]}={self.weights[t]:g}" for t in self.active_terms)
        return f"terms=({weights}), supervision_weights={self.supervision_weights}"

    # ------------------------------------------------------------------ whole objective
    def forward(self, outputs: Mapping, batch: Mapping) -> dict[str, Tensor]:
        flags = target_flags(outputs, batch)
        if flags is None or bool(flags.all()):
            return self._objective(outputs, batch)
        return self._objective_with_target_free(outputs, batch, flags)

    def _objective_with_target_free(self, outputs: Mapping, batch: Mapping, flags: Tensor) -> dict[str, Tensor]:
        """The objective of a batch holding target-free samples (``flags`` False; see the module docstring)."""
        logits = outputs["class_logits"]
        device = logits.device
        flags = flags.to(device)
        batch_size = int(flags.shape[0])
        positive, negative = flags.nonzero().squeeze(1), (~flags).nonzero().squeeze(1)
        count = int(positive.numel())
        aux_outputs = list(outputs.get("aux_outputs") or ())
        present = [int(aux["layer"]) for aux in aux_outputs]
        if count:
            losses = self._objective(select_samples(outputs, positive, batch_size),
                                     select_samples(batch, positive, batch_size))
        else:
            losses = self._target_free_only(outputs, present)
        if self.is_active("loss_class"):
            layer_weights = self.layer_weights_for(present) if aux_outputs else {}
            norm = max(count, 1)  # the positives' num_boxes
            losses["loss_class"] = losses["loss_class"] + self._no_object_class_sum(logits, negative) / norm
            for aux in aux_outputs:
                layer = int(aux["layer"])
                key = f"inter_{layer}_loss_class"
                if key in losses:
                    extra = self._no_object_class_sum(aux["class_logits"], negative) / norm
                    losses[key] = losses[key] + layer_weights[layer] * extra
        losses["loss"] = self.total(losses, device)
        return losses

    def _no_object_class_sum(self, class_logits: Tensor, samples: Tensor) -> Tensor:
        """Sigmoid focal loss of every query of ``samples`` against label 0 ("no object"), summed."""
        logits = sanitize_class_logits(class_logits.index_select(0, samples.to(class_logits.device)))
        return sigmoid_focal_loss(logits, torch.zeros_like(logits), self.focal_alpha, self.focal_gamma).sum()

    def _target_free_only(self, outputs: Mapping, layers: Sequence[int]) -> dict[str, Tensor]:
        """Every loss key of the batch's stages as a zero connected to the predictions it would read (no
        gradient, yet every head takes part in backward, as DDP wants); the objectness term is added after."""
        zero = _connected_zero(outputs)
        losses: dict[str, Tensor] = {}
        keys = self.expected_keys(layers) - {"loss"}
        for key in sorted(keys, key=_key_order):
            if key == "loss_contrastive":
                if "contrastive_loss" in outputs:  # the head's own (a connected zero: no target to pool)
                    losses[key] = outputs["contrastive_loss"]
                continue
            if key.startswith("inter_"):
                layer = int(key.split("_")[1])
                aux = next(a for a in outputs["aux_outputs"] if int(a["layer"]) == layer)
                losses[key] = _connected_zero(aux)
            else:
                losses[key] = zero
        return losses

    def _objective(self, outputs: Mapping, batch: Mapping) -> dict[str, Tensor]:
        """The official objective of a batch whose samples all show their target."""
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
        aux_outputs = list(outputs.get("aux_outputs") or ())
        for index, aux in enumerate(aux_outputs):
            if "layer" not in aux:
                raise KeyError(f"outputs['aux_outputs'][{index}] has no 'layer' key")
        present = [int(aux["layer"]) for aux in aux_outputs]
        layer_weights = self.layer_weights_for(present) if aux_outputs else {}
        for index, aux in enumerate(aux_outputs):
            layer = int(aux["layer"])
            pose = self.pose_supervised(layer, present)
            stages.append({"preds": aux, "terms": self.layer_terms(pose=pose), "with_metrics": False,
                           "where": f"outputs['aux_outputs'][{index}] (layer {layer})", "layer": layer})
        found = self._stages(stages, batch, cache)
        losses = found[0]
        if self.is_active("loss_contrastive") and "contrastive_loss" in outputs:
            losses["loss_contrastive"] = outputs["contrastive_loss"]
        for stage, values in zip(stages[1:], found[1:]):
            layer = stage["layer"]
            weight = layer_weights[layer]
            for term, value in values.items():
                losses[f"inter_{layer}_{term}"] = weight * value
        losses["loss"] = self.total(losses, device)
        return losses

    @staticmethod
    def term_of(key: str) -> str | None:
        """The term name of a loss key (``inter_4_loss_bbox`` -> ``loss_bbox``); None for non-loss keys."""
        if key in ALL_TERMS:
            return key
        if key.startswith("inter_"):
            term = key.split("_", 2)[-1]
            return term if term in ALL_TERMS else None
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


def target_flags(outputs: Mapping, batch: Mapping) -> Tensor | None:
    """``batch['has_target']`` as a bool [B] tensor (None without the key), checked against the batch size."""
    flags = batch.get("has_target")
    if flags is None:
        return None
    flags = torch.as_tensor(flags).bool().reshape(-1)
    logits = outputs.get("class_logits")
    size = logits.shape[0] if isinstance(logits, Tensor) else batch["target_box"].shape[0]
    if flags.shape[0] != size:
        raise ValueError(f"batch['has_target'] has {flags.shape[0]} entries for a batch of {size}")
    return flags


def select_samples(values: Mapping, index: Tensor, batch_size: int) -> dict:
    """The samples ``index`` of a batch or of network outputs: every tensor with a leading batch axis of
    ``batch_size`` (differentiably, ``index_select``), the same in ``aux_outputs``; other entries as they are."""
    out: dict = {}
    for key, value in values.items():
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == batch_size:
            out[key] = value.index_select(0, index.to(value.device))
        elif key == "aux_outputs" and isinstance(value, (list, tuple)):
            out[key] = [select_samples(aux, index, batch_size) for aux in value]
        else:
            out[key] = value
    return out


def _connected_zero(preds: Mapping) -> Tensor:
    """0 times every floating prediction tensor of one stage (non-finite values zeroed first): a zero whose
    backward reaches those predictions with zero gradients."""
    tensors = [value for value in preds.values() if isinstance(value, Tensor) and value.is_floating_point()]
    parts = [value.float().nan_to_num(0.0, 0.0, 0.0).sum() for value in tensors if value.requires_grad]
    if not parts:
        return torch.zeros((), device=tensors[0].device if tensors else None)
    return torch.stack(parts).sum() * 0.0


def _key_order(key: str) -> tuple[int, int]:
    """Final terms first, then each layer's, in ``ALL_TERMS`` order (the order ``forward`` returns them)."""
    term = GAGeoCriterion.term_of(key) or key
    layer = int(key.split("_")[1]) if key.startswith("inter_") else -1
    return (layer, ALL_TERMS.index(term) if term in ALL_TERMS else len(ALL_TERMS))
