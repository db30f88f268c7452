"""GeoLocMetrics: the paper's evaluation metrics as a torchmetrics ``Metric``, overall and per group.

Per sample it computes exactly the official values (``gageo.metrics.functional.per_sample_metrics``) and
accumulates them in sum / count states (``dist_reduce_fx="sum"``), so a DDP sync gives the
single-process result (integer-valued quantities bit for bit, the others up to float64 summation order).
Groups follow the official summary: one slot per label of ``task_type``, ``size_category``,
``shape_category`` and per (task, size) and (task, shape) pair, all fixed at construction so that every
rank holds states of the same shape. Samples whose label is not among the known values count overall
only, as in the official evaluator.

``update(outputs, batch)`` reads the network output dict (``pred_boxes`` [B,Q,4] normalised cxcywh,
``bbox_scores`` or ``class_logits`` to pick the query when Q > 1 (``gageo.postprocess``), ``mask_logits``
[B,Q,S,S], optional
``rotation_matrix`` [B,3,3] and ``position`` [B,2]) and the batch (``target_box`` normalised cxcywh ->
pixel xyxy at S in float32, ``target_mask`` [B,1,S,S], ``rotation``, ``camera_position`` (clipped to
[0,1] as the official eval dataset does), ``has_rotation``, ``has_pose``, ``meta``).
``compute()`` returns a flat dict: ``macc`` (A@0.5:0.95), ``acc75``, ``acc50``, ``box_miou``,
``mask_miou``, ``mdice``, ``aae``, ``me``, ``rot_err`` (deg), ``pos_err`` (px), ``count``, and the same
per group as ``<group>/<label>/<name>`` (e.g. ``size/small/acc50``, ``task×size/drone/small/macc``).

Beside them (``camera_diagnostics``, default on) the camera diagnostics of
``gageo.metrics.camera_diagnostics``, overall and per group: ``cell_acc``, ``cell_acc1``, ``peak_prob``,
``true_cell_prob``, ``pos_err_argmax`` (from ``outputs['heatmap_logits']``), ``rot_within15``,
``rot_near90``, ``rot_near180`` (from the predicted rotation), the trivial predictors ``pos_err_centre``
and ``rot_err_identity`` (ground truth only), and, overall only, the oracle bounds fitted on the whole
evaluated set (``split_bounds``: ``pos_err_given_target``, ``pos_err_given_target_heading``,
``rot_err_best_constant``, ``rot_err_given_heading``; they need every sample, so the ground truth of the
samples with both pose flags is kept in a ``cat`` state).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from gageo.box_ops import cxcywh_norm_to_xyxy_px
from gageo.metrics.camera_diagnostics import heatmap_diagnostics, rotation_split, split_bounds, trivial_errors
from gageo.metrics.functional import (
    DEFAULT_GROUP_VALUES,
    DET_THRESHOLDS,
    GROUP_PREFIX,
    per_sample_metrics,
)
from gageo.postprocess import select_best

# Accumulated per-sample quantities (columns of the `sums` state).
SUM_FIELDS: tuple[str, ...] = (
    "det_iou", "det_hits", "acc50", "acc75", "mask_iou", "mask_dice", "mask_aae", "mask_me", "rot_err_deg",
    "pos_err_px",
)
# Columns of the `counts` state: all samples, samples with a rotation GT, samples with a position GT.
COUNT_FIELDS: tuple[str, ...] = ("count", "rot_count", "pos_count")
# Names in compute() -> (sum field, count field, divisor per sample).
REPORTED: dict[str, tuple[str, str, float]] = {
    "macc": ("det_hits", "count", float(len(DET_THRESHOLDS))),
    "acc75": ("acc75", "count", 1.0),
    "acc50": ("acc50", "count", 1.0),
    "box_miou": ("det_iou", "count", 1.0),
    "mask_miou": ("mask_iou", "count", 1.0),
    "mdice": ("mask_dice", "count", 1.0),
    "aae": ("mask_aae", "count", 1.0),
    "me": ("mask_me", "count", 1.0),
    "rot_err": ("rot_err_deg", "rot_count", 1.0),
    "pos_err": ("pos_err_px", "pos_count", 1.0),
}
METRIC_NAMES: tuple[str, ...] = (*REPORTED, "count")

# The camera diagnostics (gageo.metrics.camera_diagnostics), accumulated in the same sums after the
# official fields: name in compute() -> count field (the samples that have the value).
DIAGNOSTICS: dict[str, str] = {
    "cell_acc": "heatmap_count", "cell_acc1": "heatmap_count", "peak_prob": "heatmap_count",
    "true_cell_prob": "heatmap_count", "pos_err_argmax": "heatmap_count",
    "rot_within15": "rot_count", "rot_near90": "rot_count", "rot_near180": "rot_count",
    "pos_err_centre": "pos_gt_count", "rot_err_identity": "rot_gt_count",
}
DIAGNOSTIC_COUNTS: tuple[str, ...] = ("heatmap_count", "pos_gt_count", "rot_gt_count")
# a kept ground-truth sample for the split bounds: camera (x, y), target centre (x, y), rotation (9)
BOUND_SAMPLE_WIDTH = 13


def _numpy(value) -> np.ndarray:
    """A host array; reduced-precision floats (bf16 / fp16 outputs of an autocast forward, which numpy
    cannot hold) become float32, the precision of every metric rule."""
    if isinstance(value, Tensor):
        value = value.detach()
        if value.is_floating_point() and value.dtype not in (torch.float32, torch.float64):
            value = value.float()
        return value.to("cpu").numpy()
    return np.asarray(value)


class GeoLocMetrics(Metric):
    """Acc@0.5, Acc@0.75, mAcc, box mIoU, mask mIoU, mDice, AAE, ME, rotation and position error.

    Args:
        image_size: model resolution S; boxes and positions are scaled by S, masks must be S x S.
        group_keys: ``meta`` keys to group by (any of ``task_type``, ``size_category``, ``shape_category``
            or other keys together with ``group_values``).
        group_values: known labels per group key (default: the official ones).
        cross_groups: pairs of group keys reported jointly (default: task x size, task x shape).
        camera_diagnostics: also accumulate and report the camera diagnostics (module docstring).
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = None

    def __init__(
        self,
        image_size: int,
        group_keys: Sequence[str] = ("task_type", "size_category", "shape_category"),
        group_values: Mapping[str, Sequence[str]] | None = None,
        cross_groups: Sequence[Sequence[str]] = (("task_type", "size_category"), ("task_type", "shape_category")),
        camera_diagnostics: bool = True,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.image_size = int(image_size)
        self.camera_diagnostics = bool(camera_diagnostics)
        self.sum_fields = SUM_FIELDS + (tuple(DIAGNOSTICS) if self.camera_diagnostics else ())
        self.count_fields = COUNT_FIELDS + (DIAGNOSTIC_COUNTS if self.camera_diagnostics else ())
        values = dict(DEFAULT_GROUP_VALUES)
        values.update({k: tuple(v) for k, v in (group_values or {}).items()})
        self.group_keys = tuple(group_keys)
        missing = [k for k in self.group_keys if k not in values]
        if missing:
            raise ValueError(f"no known labels for group key(s) {missing}; pass group_values")
        self.group_values = {k: tuple(values[k]) for k in self.group_keys}
        self.cross_groups = tuple(tuple(pair) for pair in cross_groups if all(k in self.group_keys for k in pair))
        # Slot 0 = overall; then one slot per label, then per label pair (official summary order).
        self.slots: list[tuple[str, dict[str, str]]] = [("", {})]
        for key in self.group_keys:
            prefix = GROUP_PREFIX.get(key, key)
            self.slots += [(f"{prefix}/{value}", {key: value}) for value in self.group_values[key]]
        firsts = dict.fromkeys(pair[0] for pair in self.cross_groups)
        for first in firsts:
            for label in self.group_values[first]:
                for a, b in (pair for pair in self.cross_groups if pair[0] == first):
                    name = f"{GROUP_PREFIX.get(a, a)}×{GROUP_PREFIX.get(b, b)}"
                    self.slots += [(f"{name}/{label}/{value}", {a: label, b: value})
                                   for value in self.group_values[b]]
        num_slots = len(self.slots)
        self.add_state("sums", torch.zeros(num_slots, len(self.sum_fields), dtype=torch.float64),
                       dist_reduce_fx="sum")
        self.add_state("counts", torch.zeros(num_slots, len(self.count_fields), dtype=torch.int64),
                       dist_reduce_fx="sum")
        if self.camera_diagnostics:
            self.add_state("bound_samples", default=[], dist_reduce_fx="cat")

    # ------------------------------------------------------------------ update
    def update(self, outputs: Mapping | None = None, batch: Mapping | None = None,  # type: ignore[override]
               **samples) -> None:
        """Add one batch: the network output dict and the batch it was computed on.

        (Called with keyword arguments only, it adds samples in the official evaluator's terms; use
        ``update_samples`` for that, which goes through here so torchmetrics' bookkeeping stays right.)
        """
        if outputs is None and batch is None:
            self._accumulate(**samples)
            return
        if outputs is None or batch is None or samples:
            raise TypeError("GeoLocMetrics.update takes (outputs, batch); use update_samples(...) for raw samples")
        for key in ("pred_boxes", "mask_logits"):
            if key not in outputs:
                raise KeyError(f"GeoLocMetrics.update: outputs have no {key!r}")
        for key in ("target_box", "target_mask"):
            if key not in batch:
                raise KeyError(f"GeoLocMetrics.update: batch has no {key!r}")
        pred_boxes, mask_logits = outputs["pred_boxes"], outputs["mask_logits"]
        if pred_boxes.dim() != 3 or mask_logits.dim() != 4:
            raise ValueError(f"pred_boxes must be [B,Q,4] and mask_logits [B,Q,H,W]; got "
                             f"{tuple(pred_boxes.shape)} and {tuple(mask_logits.shape)}")
        best = select_best(outputs)  # official: the most confident query (the inference pipeline's choice too)
        prob = torch.sigmoid(best.mask_logits.float())
        target_mask = batch["target_mask"]
        target_mask = target_mask[:, 0] if target_mask.dim() == 4 else target_mask
        size = (self.image_size, self.image_size)
        if tuple(prob.shape[-2:]) != size or tuple(target_mask.shape[-2:]) != size:
            raise ValueError(
                f"GeoLocMetrics(image_size={self.image_size}) needs S x S masks; got outputs['mask_logits'] "
                f"{tuple(mask_logits.shape)} and batch['target_mask'] {tuple(batch['target_mask'].shape)}"
            )
        gt_xyxy = cxcywh_norm_to_xyxy_px(_numpy(batch["target_box"]), self.image_size)
        # Without a has_rotation / has_pose flag every sample counts (per_sample_metrics reads None so).
        pose: dict = {}
        if "rotation_matrix" in outputs and "rotation" in batch:
            pose["pred_rotation"] = _numpy(outputs["rotation_matrix"])
            pose["gt_rotation"] = _numpy(batch["rotation"])
            pose["has_rotation"] = batch.get("has_rotation")
        if "position" in outputs and "camera_position" in batch:
            pose["pred_position"] = _numpy(outputs["position"])
            pose["gt_position"] = np.clip(_numpy(batch["camera_position"]).astype(np.float32), 0.0, 1.0)
            pose["has_pose"] = batch.get("has_pose")
        if self.camera_diagnostics:
            pose.update(self._diagnostic_inputs(outputs, batch, int(pred_boxes.shape[0])))
        meta = batch.get("meta") or {}
        groups = {k: meta[k] for k in self.group_keys if k in meta}
        self._accumulate(_numpy(best.box_cxcywh), gt_xyxy, _numpy(prob), _numpy(target_mask),
                         groups=groups, **pose)

    def update_samples(
        self,
        pred_box_cxcywh,
        gt_box_xyxy,
        pred_mask_prob,
        gt_mask,
        groups: Mapping[str, Sequence] | None = None,
        **pose,
    ) -> None:
        """Add samples given in the official evaluator's terms (see ``per_sample_metrics``).

        ``groups`` maps group keys to one label per sample; ``pose`` takes ``pred_rotation``,
        ``gt_rotation``, ``has_rotation``, ``pred_position``, ``gt_position``, ``has_pose``.
        """
        self.update(pred_box_cxcywh=pred_box_cxcywh, gt_box_xyxy=gt_box_xyxy, pred_mask_prob=pred_mask_prob,
                    gt_mask=gt_mask, groups=groups, **pose)

    @staticmethod
    def _diagnostic_inputs(outputs: Mapping, batch: Mapping, num: int) -> dict:
        """What the diagnostics read besides the official inputs: the heatmap logits and the ground truth
        of the batch whatever the outputs hold (the trivial predictors and the bounds need no prediction)."""
        out: dict = {}
        if "heatmap_logits" in outputs:
            out["heatmap_logits"] = _numpy(outputs["heatmap_logits"])
        if "camera_position" in batch:
            out["gt_position"] = np.clip(_numpy(batch["camera_position"]).astype(np.float32), 0.0, 1.0)
            out["has_pose"] = _numpy(batch.get("has_pose", np.ones(num, bool))).astype(bool)
        if "rotation" in batch:
            out["gt_rotation"] = _numpy(batch["rotation"])
            out["has_rotation"] = _numpy(batch.get("has_rotation", np.ones(num, bool))).astype(bool)
        return out

    def _diagnostics(self, gt_box_xyxy, pose: Mapping, num: int) -> dict:
        """The per-sample diagnostics (NaN where a sample has no value) and this batch's bound samples."""
        out = {name: np.full(num, np.nan) for name in DIAGNOSTICS}
        gt_pos, gt_rot = pose.get("gt_position"), pose.get("gt_rotation")
        has_pose = np.ones(num, bool) if pose.get("has_pose") is None else np.asarray(pose["has_pose"], bool).reshape(-1)
        has_rot = (np.ones(num, bool) if pose.get("has_rotation") is None
                   else np.asarray(pose["has_rotation"], bool).reshape(-1))
        if gt_pos is not None and has_pose.any():
            gt_pos = np.asarray(gt_pos, np.float32).reshape(-1, 2)
            out["pos_err_centre"][has_pose] = trivial_errors(gt_pos[has_pose], None, self.image_size)["pos_err_centre"]
            logits = pose.get("heatmap_logits")
            if logits is not None:
                for name, value in heatmap_diagnostics(np.asarray(logits)[has_pose], gt_pos[has_pose],
                                                       self.image_size).items():
                    out[name][has_pose] = value
        if gt_rot is not None and has_rot.any():
            gt_rot = np.asarray(gt_rot, np.float32).reshape(-1, 3, 3)
            out["rot_err_identity"][has_rot] = trivial_errors(None, gt_rot[has_rot], self.image_size)["rot_err_identity"]
            pred_rot = pose.get("pred_rotation")
            if pred_rot is not None:
                for name, value in rotation_split(np.asarray(pred_rot)[has_rot], gt_rot[has_rot]).items():
                    out[name][has_rot] = value
        if gt_pos is not None and gt_rot is not None:
            keep = has_pose & has_rot
            if keep.any():
                box = np.asarray(gt_box_xyxy, np.float64).reshape(-1, 4)[keep]
                centre = np.stack([box[:, 0] + box[:, 2], box[:, 1] + box[:, 3]], 1) / (2.0 * self.image_size)
                rows = np.concatenate([gt_pos[keep].astype(np.float64), centre,
                                       gt_rot[keep].reshape(-1, 9).astype(np.float64)], axis=1)
                # flat float32 (the metrics' precision of these inputs): every rank's tensor is 1-D of the
                # metric's dtype, as the empty one torchmetrics gathers for a rank that kept none
                self.bound_samples.append(torch.from_numpy(rows.reshape(-1).astype(np.float32)).to(self.sums.device))
        return out

    def _accumulate(self, pred_box_cxcywh, gt_box_xyxy, pred_mask_prob, gt_mask,
                    groups: Mapping[str, Sequence] | None = None, **pose) -> None:
        # the heatmap is the diagnostics' own input; the ground truth stays in ``pose`` for both
        diagnostic_inputs = {"heatmap_logits": pose.pop("heatmap_logits")} if "heatmap_logits" in pose else {}
        values = per_sample_metrics(_numpy(pred_box_cxcywh), _numpy(gt_box_xyxy), _numpy(pred_mask_prob),
                                    _numpy(gt_mask), self.image_size,
                                    **{k: None if v is None else _numpy(v) for k, v in pose.items()})
        num = values["det_iou"].shape[0]
        member = self._membership(groups or {}, num)
        present_columns = [np.ones(num, bool), ~np.isnan(values["rot_err_deg"]), ~np.isnan(values["pos_err_px"])]
        if self.camera_diagnostics:
            values = {**values, **self._diagnostics(gt_box_xyxy, {**pose, **diagnostic_inputs}, num)}
            present_columns += [~np.isnan(values["cell_acc"]), ~np.isnan(values["pos_err_centre"]),
                                ~np.isnan(values["rot_err_identity"])]
        table = np.stack([np.nan_to_num(values[k], nan=0.0) for k in self.sum_fields], axis=1)
        present = np.stack(present_columns, axis=1)
        sums = member.T.astype(np.float64) @ table
        counts = member.T.astype(np.int64) @ present.astype(np.int64)
        self.sums += torch.from_numpy(sums).to(self.sums.device)
        self.counts += torch.from_numpy(counts).to(self.counts.device)

    def _membership(self, groups: Mapping[str, Sequence], num: int) -> np.ndarray:
        labels: dict[str, np.ndarray] = {}
        for key, values in groups.items():
            values = list(values)
            if len(values) != num:
                raise ValueError(f"batch['meta'][{key!r}] has {len(values)} labels for {num} samples")
            labels[key] = np.asarray([None if v is None else str(v) for v in values], dtype=object)
        member = np.zeros((num, len(self.slots)), dtype=bool)
        for slot, (_, condition) in enumerate(self.slots):
            keep = np.ones(num, bool)
            for key, value in condition.items():
                keep &= (labels[key] == value) if key in labels else False
            member[:, slot] = keep
        return member

    # ------------------------------------------------------------------ compute
    def compute(self) -> dict[str, float]:  # type: ignore[override]
        sums = self.sums.detach().cpu().double().numpy()
        counts = self.counts.detach().cpu().numpy()
        result: dict[str, float] = {}
        for slot, (name, _) in enumerate(self.slots):
            count = int(counts[slot, 0])
            if slot and count == 0:
                continue  # empty groups are not reported (official)
            prefix = f"{name}/" if name else ""
            for metric, (field, count_field, per_sample) in REPORTED.items():
                denominator = counts[slot, COUNT_FIELDS.index(count_field)] * per_sample
                value = sums[slot, SUM_FIELDS.index(field)] / denominator if denominator else float("nan")
                result[prefix + metric] = float(value)
            if self.camera_diagnostics:
                for metric, count_field in DIAGNOSTICS.items():
                    denominator = counts[slot, self.count_fields.index(count_field)]
                    value = sums[slot, self.sum_fields.index(metric)] / denominator if denominator else float("nan")
                    result[prefix + metric] = float(value)
            result[prefix + "count"] = count
        if self.camera_diagnostics:
            result.update(self._bounds())
        return result

    def _bounds(self) -> dict[str, float]:
        """The split bounds over every kept ground-truth sample (all ranks' after a sync)."""
        kept = self.bound_samples
        if isinstance(kept, list) and not kept:
            return split_bounds(np.zeros((0, 2)), np.zeros((0, 4)), np.zeros((0, 3, 3)), self.image_size)
        rows = dim_zero_cat(kept).detach().cpu().double().numpy().reshape(-1, BOUND_SAMPLE_WIDTH)
        box = np.concatenate([rows[:, 2:4], np.zeros((rows.shape[0], 2))], axis=1)  # pose_bounds reads the centre
        return split_bounds(rows[:, :2], box, rows[:, 4:].reshape(-1, 3, 3), self.image_size)
