"""Training-step throughput of the tiny preset (laptop scale): the step before and after issue 17, side by side.

Times forward + criterion + backward + AdamW step of the tiny GAGeo at the laptop resolution on a fixed
random batch (the three prompt types in turn, contrastive on, deep supervision on: the ``make train``
network and criterion), in one process, **before** (the step as it was: the per-stage criterion loop, the
per-sample scipy matcher, the per-tensor AdamW; kept below as ``LegacyGAGeoCriterion`` & co.) and **after**
(the stacked criterion and the opt-in fused AdamW, ``model.optimizer.fused=true``), taking turns step by
step so that a busy machine slows both alike; pairs/s of each and the ratio. The ``lightning``
rows run the real ``GAGeoLitModule.training_step`` inside ``Trainer.fit`` (gradient clipping at 1.0, the
non-finite guard, logging, the per-step prompt draw and seeding, an in-memory loader), before / after the
same way. ``--bf16`` adds the step under ``torch.autocast("cpu", dtype=torch.bfloat16)`` and ``--batches``
other batch sizes (per-pair throughput). The roofline header (``roofline.py``) comes first; each row gives
the step's FLOPs (forward + backward, ``FlopCounterMode``) and the achieved fraction of the matmul peak of its
precision measured in the same run, and a short profile table (op groups by self CPU time, one block of
steps per variant) says where the time goes; ``profile_train_step.py`` has the long version.

    python benchmarks/bench_train_step.py [--steps 6] [--rounds 3] [--batches 8,16,32] [--bf16] [--no-lightning]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_note, run_isolated, write_profile_table, write_table  # noqa: E402
from roofline import (  # noqa: E402
    achieved,
    count_flops,
    peak_for,
    peak_rss_mb,
    print_header,
    profile_groups,
)

PROMPTS = ("point", "box", "mask")


def make_batch(batch: int = 8, image_size: int = 112, seed: int = 0) -> dict:
    """A fixed random training batch with every key the step reads (``gageo.data.schema``)."""
    import torch

    s = image_size
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(batch, 1, s, s)
    mask[:, :, s // 3 : s // 2, s // 3 : s // 2] = 1
    ref_mask = torch.zeros(batch, 1, s, s)
    for i in range(batch):  # a different target per sample
        x, y = int(torch.randint(4, s // 2, (1,), generator=g)), int(torch.randint(4, s // 2, (1,), generator=g))
        ref_mask[i, :, y : y + s // 4, x : x + s // 5] = 1
    boxes = []
    for i in range(batch):
        nz = ref_mask[i, 0].nonzero()
        y0, x0 = nz.min(0).values.tolist()
        y1, x1 = (nz.max(0).values + 1).tolist()
        boxes.append([(x0 + x1) / 2 / s, (y0 + y1) / 2 / s, (x1 - x0) / s, (y1 - y0) / s])
    q, _ = torch.linalg.qr(torch.randn(batch, 3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.det(q))[:, None, None]
    return {
        "query_image": torch.rand(batch, 3, s, s, generator=g),
        "reference_image": torch.rand(batch, 3, s, s, generator=g),
        "prompt_point": torch.full((batch, 2), s * 0.4),
        "prompt_box": torch.tensor([[s / 3, s / 3, s / 6, s / 6]]).repeat(batch, 1),
        "prompt_mask": mask,
        "target_box": torch.tensor(boxes, dtype=torch.float32),
        "target_mask": ref_mask,
        "camera_position": torch.rand(batch, 2, generator=g),
        "rotation": q.float(),
        "has_pose": torch.ones(batch, dtype=torch.bool),
        "has_rotation": torch.ones(batch, dtype=torch.bool),
    }


def build_step(impl: str, batch: int = 8, image_size: int = 112, seed: int = 0, bf16: bool = False,
               net=None):
    """(step(i) -> losses dict, net, optimizer) of the plain training step, ``impl`` "before" | "after".

    ``step(i)`` runs prompt type ``PROMPTS[i % 3]``: forward with the contrastive masks, criterion,
    backward, AdamW step."""
    import copy

    import torch

    from gageo.losses import GAGeoCriterion
    from gageo.models import build_gageo

    if net is None:
        torch.manual_seed(seed)
        net = build_gageo(size="tiny", image_size=image_size)
    net = copy.deepcopy(net).train()
    criterion_cls = LegacyGAGeoCriterion if impl == "before" else GAGeoCriterion
    criterion = criterion_cls()
    criterion.bind_network(net)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, **({"fused": True} if impl == "after" else {}))
    data = make_batch(batch, image_size, seed)

    def step(i: int) -> dict:
        inputs = {**data, "prompt_type": PROMPTS[i % 3], "contrastive_query_mask": data["prompt_mask"],
                  "contrastive_reference_mask": data["target_mask"]}
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = net(inputs)
            losses = criterion(out, data)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        return losses

    return step, net, opt


def _alternate(steps: Mapping[str, object], n: int, rounds: int, warmup: int = 3) -> dict[str, float]:
    """Median seconds per step of each callable over ``rounds`` x ``n`` steps, the variants taking turns
    step by step (A B A B ...), so that a machine whose load changes slows each variant alike."""
    times: dict[str, list[float]] = {k: [] for k in steps}
    counters = {k: 0 for k in steps}
    for name, fn in steps.items():
        for _ in range(warmup):
            fn(counters[name])
            counters[name] += 1
    for _ in range(rounds * n):
        for name, fn in steps.items():
            t0 = time.perf_counter()
            fn(counters[name])
            times[name].append(time.perf_counter() - t0)
            counters[name] += 1
    return {k: statistics.median(v) for k, v in times.items()}


def _cycling(fn):
    """``fn(i)`` with i = 0, 1, 2, ... on successive calls (the prompt type turns as in the timing)."""
    counter = iter(range(1 << 30))
    return lambda: fn(next(counter))


def plain_case(batch: int = 8, steps: int = 6, rounds: int = 3, bf16: bool = False, profile: bool = True) -> dict:
    import torch

    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=112)
    fns = {"before": build_step("before", batch, net=net)[0], "after": build_step("after", batch, net=net)[0]}
    if bf16:
        fns["after_bf16"] = build_step("after", batch, net=net, bf16=True)[0]
    t = _alternate(fns, steps, rounds)
    out = {f"{k}_step_s": v for k, v in t.items()}
    out.update({f"{k}_pairs_s": batch / v for k, v in t.items()})
    # after the timing, so neither disturbs it: FLOPs of one point-prompt step (forward + backward), and the
    # profile of a few steps over the three prompts
    out.update({f"{k}_flops": count_flops(lambda fn=fn: fn(0)) for k, fn in fns.items()})
    out["peak_rss_mb"] = peak_rss_mb()
    if profile:
        out["profile"] = {k: profile_groups(_cycling(fn)) for k, fn in fns.items()}
    return out


# ====================================================================== the step before issue 17
# A frozen copy of the training step as it was before the issue-17 speed-up, so that this benchmark can
# time "before" and "after" in one run and tests/test_train_step_equivalence.py can check that both
# compute the same losses and gradients: the criterion's per-stage loop (one set of ops per supervised
# layer), the matcher's per-sample scipy loop, the non-finite gradient guard's per-tensor loop, and the
# default (per-tensor) AdamW. Not used by gageo itself.

import lightning.pytorch as pl  # noqa: E402
import numpy as _np  # noqa: E402
import torch as _torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402
from torch import Tensor  # noqa: E402

from gageo.box_ops import box_cxcywh_to_xyxy, box_iou_and_giou  # noqa: E402
from gageo.engine.lit_module import GAGeoLitModule  # noqa: E402
from gageo.losses.criterion import GROUNDING_TERMS, GAGeoCriterion  # noqa: E402
from gageo.losses.functional import (  # noqa: E402
    heatmap_target,
    masked_mean,
    resize_target_mask,
    rotation_cosine,
    sanitize_class_logits,
    sanitize_pred_boxes,
    validate_target_boxes,
)
from gageo.losses.matcher import HungarianMatcher  # noqa: E402
from gageo.losses.stages import _flag  # noqa: E402

torch = _torch
np = _np


def sigmoid_focal_loss_sum(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Sigmoid focal loss (RetinaNet), **summed** over all elements; the caller divides by the box count."""
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * ((1 - p_t) ** gamma)
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss.sum()


def dice_loss(prob: Tensor, target: Tensor, smooth: float = 1.0) -> Tensor:
    """Mean over the batch of 1 - (2 sum(p t) + smooth) / (sum(p) + sum(t) + smooth); inputs [B,H,W]."""
    prob, target = prob.flatten(1), target.flatten(1)
    dice = (2.0 * (prob * target).sum(1) + smooth) / (prob.sum(1) + target.sum(1) + smooth)
    return (1.0 - dice).mean()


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
    logits = logits.float()
    if logits.dim() != 3:
        raise ValueError(f"heatmap_logits must be [B,H,W]; got {tuple(logits.shape)}")
    batch, height, width = logits.shape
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
    neg_loss = log_not_p * torch.pow(pred, alpha) * neg_weights * neg_inds
    num_pos = pos_inds.sum().clamp_min(1.0)
    focal = -(pos_loss.sum() + neg_loss.sum()) / num_pos
    return torch.log1p(focal), target, row, col



class LegacyHungarianMatcher(HungarianMatcher):
    """The matcher before issue 17: per-sample ``linear_sum_assignment`` on the CPU."""

    @torch.no_grad()
    def forward(self, pred_boxes: Tensor, class_logits: Tensor, target_box: Tensor) -> Tensor:
        if pred_boxes.dim() != 3 or pred_boxes.shape[-1] != 4:
            raise ValueError(f"pred_boxes must be [B,Q,4]; got {tuple(pred_boxes.shape)}")
        if class_logits.shape[:2] != pred_boxes.shape[:2]:
            raise ValueError(
                f"class_logits {tuple(class_logits.shape)} does not match pred_boxes {tuple(pred_boxes.shape)}"
            )
        if pred_boxes.shape[1] == 1:
            return torch.zeros(pred_boxes.shape[0], dtype=torch.long, device=pred_boxes.device)
        costs = self.cost_matrix(pred_boxes, class_logits, target_box).cpu().numpy()
        matched = np.empty(costs.shape[0], dtype=np.int64)
        for sample, cost in enumerate(costs):
            rows, _ = linear_sum_assignment(cost[:, None])
            matched[sample] = rows[0]
        return torch.from_numpy(matched).to(pred_boxes.device)


class LegacyGAGeoCriterion(GAGeoCriterion):
    """The criterion before issue 17: each stage (final outputs, each supervised layer) computed on its own."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        m = self.matcher
        self.matcher = LegacyHungarianMatcher(m.cost_class, m.cost_bbox, m.cost_giou)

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
        grounding = [t for t in terms if t in GROUNDING_TERMS]
        needs_match = bool(grounding) or with_metrics
        if needs_match:
            for key in ("pred_boxes", "class_logits"):
                if key not in preds:
                    raise KeyError(f"{where} has no {key!r}, needed by the box / class / mask terms")
            target_box = cache["target_box"]
            matched = self.matcher(preds["pred_boxes"], preds["class_logits"], target_box)
            rows = torch.arange(matched.shape[0], device=matched.device)
            boxes = sanitize_pred_boxes(preds["pred_boxes"])[rows, matched]  # official dtypes (docs/precision.md)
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
                logits = sanitize_class_logits(preds["class_logits"])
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
        logits = mask_logits[rows, matched]  # in the logits' dtype, as officially (docs/precision.md)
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
        aux_outputs = list(outputs.get("aux_outputs") or ())
        if aux_outputs:
            for index, aux in enumerate(aux_outputs):
                if "layer" not in aux:
                    raise KeyError(f"outputs['aux_outputs'][{index}] has no 'layer' key")
            present = [int(aux["layer"]) for aux in aux_outputs]
            layer_weights = self.layer_weights_for(present)
            for index, aux in enumerate(aux_outputs):
                layer = int(aux["layer"])
                terms = self.layer_terms(pose=self.pose_supervised(layer, present))
                stage = self._stage(aux, batch, terms, cache, with_metrics=False,
                                    where=f"outputs['aux_outputs'][{index}] (layer {layer})")
                weight = layer_weights[layer]
                for term, value in stage.items():
                    losses[f"inter_{layer}_{term}"] = weight * value
        losses["loss"] = self.total(losses, device)
        return losses


def legacy_gradients_finite(params) -> bool:
    """The non-finite gradient guard before issue 17 (``GAGeoLitModule.on_before_optimizer_step``)."""
    return all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)


class LegacyLitModule(GAGeoLitModule):
    """``GAGeoLitModule`` with the non-finite gradient guard as it was before issue 17 (one check and one
    host sync per parameter tensor)."""

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        # runs after backward (and accumulation) and before clipping / the optimizer step
        # DeepSpeed: a loss-only guard. The gradients are not in p.grad (ZeRO moves them into its partitioned
        # buffers during backward; the optimizer's params are its flat fp32 partitions, whose .grad is set
        # only inside its step), so a p.grad check would see nothing and pass every step (checked on
        # DeepSpeed 0.20.3); DeepSpeed itself skips a step whose gradient is non-finite (its
        # bf16.check_grad_overflow, on by default there). This hook then runs on every micro-batch
        # (DeepSpeed accumulates itself). A non-finite loss is still caught in training_step.
        deepspeed = self._trainer is not None and isinstance(self.trainer.strategy, pl.strategies.DeepSpeedStrategy)
        finite = True
        if not deepspeed:
            finite = all(p.grad is None or bool(torch.isfinite(p.grad).all())
                         for group in optimizer.param_groups for p in group["params"])
        if not finite:
            for group in optimizer.param_groups:
                for p in group["params"]:
                    p.grad = None  # AdamW skips parameters without gradient: the step is a no-op
            if self._step_loss_finite:
                self._record_nonfinite("gradient", float("nan"))
        elif self._step_loss_finite:
            self.nonfinite.finite_step()
        self.log("train/nonfinite_steps", float(self.nonfinite.total), on_step=True, on_epoch=False)


def _lit_module(impl: str, net, seed: int = 42):
    from functools import partial

    from gageo.engine.lit_module import GAGeoLitModule
    from gageo.losses import GAGeoCriterion
    from gageo.metrics import GeoLocMetrics

    criterion_cls = LegacyGAGeoCriterion if impl == "before" else GAGeoCriterion
    module_cls = LegacyLitModule if impl == "before" else GAGeoLitModule
    # the laptop scale's optimizer (conf/scale/laptop.yaml), the fused kernel opted in after
    optimizer = {"lr_backbone": 1e-3, "lr_new_tokens": 2e-3, "lr_heads": 1e-3, "weight_decay": 1e-4,
                 "betas": (0.9, 0.999), **({"fused": True} if impl == "after" else {})}
    return module_cls(net, criterion_cls(),
                      partial(GeoLocMetrics, image_size=112), optimizer=optimizer,
                      scheduler={"warmup_epochs": 0.5}, seed=seed)


def lightning_fit_times(impl: str, net, batch: int = 8, steps: int = 12, warmup: int = 3) -> list[float]:
    """Seconds between consecutive training batches of a real ``Trainer.fit`` (everything the loop does)."""
    import copy
    import tempfile

    import lightning.pytorch as pl
    import torch
    from lightning.pytorch.loggers import CSVLogger

    data = make_batch(batch)
    data["meta"] = {"id": [f"pair{i}" for i in range(batch)]}
    data["setup"] = ["d2s"] * batch

    class Fixed(torch.utils.data.Dataset):
        def __len__(self):
            return steps + warmup

        def __getitem__(self, i):
            return data

    stamps: list[float] = []

    class Stamp(pl.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            stamps.append(time.perf_counter())

        def on_train_end(self, trainer, module):
            stamps.append(time.perf_counter())

    module = _lit_module(impl, copy.deepcopy(net))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = pl.Trainer(accelerator="cpu", devices=1, max_epochs=1, gradient_clip_val=1.0,
                             gradient_clip_algorithm="norm", logger=CSVLogger(tmp, name="csv"), log_every_n_steps=5,
                             enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                             num_sanity_val_steps=0, limit_val_batches=0, default_root_dir=tmp, callbacks=[Stamp()])
        trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader(Fixed(), batch_size=None))
    return [b - a for a, b in zip(stamps[warmup:-1], stamps[warmup + 1:])]


def lightning_case(batch: int = 8, steps: int = 12, rounds: int = 2) -> dict:
    import torch

    from gageo.models import build_gageo

    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=112)
    times: dict[str, list[float]] = {"before": [], "after": []}
    for _ in range(rounds):
        for impl in times:
            times[impl] += lightning_fit_times(impl, net, batch, steps)
    out = {f"{k}_step_s": statistics.median(v) for k, v in times.items()}
    out.update({f"{k}_pairs_s": batch / out[f"{k}_step_s"] for k in times})
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6, help="steps per timed block")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of --steps steps per variant")
    parser.add_argument("--batches", default="8", help="batch sizes, comma-separated (per-pair throughput)")
    parser.add_argument("--bf16", action="store_true", help="also the after-step under CPU bf16 autocast")
    parser.add_argument("--no-lightning", action="store_true", help="skip the Trainer.fit rows")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-profile", action="store_true", help="skip the where-the-time-goes table")
    args = parser.parse_args(argv)
    print_header(args.threads)
    rows = []
    profiles: dict[str, dict] = {}

    def add(case: str, r: dict, variants=("before", "after", "after_bf16")) -> None:
        if "error" in r:
            rows.append({"case": case, "error": r["error"]})
            return
        base = r.get("before_pairs_s")
        for v in variants:
            if f"{v}_pairs_s" in r:
                got = achieved(r.get(f"{v}_flops"), r[f"{v}_step_s"],
                               peak_for("bf16" if v.endswith("bf16") else "fp32", args.threads))
                rows.append({"case": case, "step": v, "step_s": r[f"{v}_step_s"], "pairs_per_s": r[f"{v}_pairs_s"],
                             "ratio": r[f"{v}_pairs_s"] / base if base else None,
                             "peak_rss_mb": r.get("peak_rss_mb"), "gflop_per_step": got.get("gflop"),
                             "achieved_gflops": got.get("achieved_gflops"), "frac_of_peak": got.get("frac_of_peak")})
        if r.get("profile"):
            profiles[case] = r["profile"]

    for batch in [int(b) for b in args.batches.split(",")]:
        r = run_isolated(plain_case, threads=args.threads, batch=batch, steps=args.steps, rounds=args.rounds,
                         bf16=args.bf16, profile=not args.no_profile)
        add(f"plain step, tiny 112, batch {batch}", r)
    if not args.no_lightning:
        r = run_isolated(lightning_case, threads=args.threads, batch=8)
        add("lightning training_step, tiny 112, batch 8", r)
    write_table("train_step", rows, ["case", "step", "step_s", "pairs_per_s", "ratio", "peak_rss_mb", "gflop_per_step",
                                     "achieved_gflops", "frac_of_peak", "error"],
                f"Tiny GAGeo training step, before / after issue 17, same run ({machine_note()}, "
                f"{args.threads} threads; frac_of_peak: against the matmul peak of the step's precision)")
    for i, (case, prof) in enumerate(profiles.items()):
        write_profile_table(f"train_step_profile{'' if i == 0 else f'_{i}'}", prof, f"Where the step's time goes, {case}",
                            ratio_to=[("after", "before"), ("after_bf16", "after")])


if __name__ == "__main__":
    main()
