"""GAGeoLitModule: the Lightning wrapper that trains, validates and tests a built GAGeo network.

It receives a built network (``gageo.models.GAGeo``), a built criterion (``gageo.losses.GAGeoCriterion``)
and a metrics factory (a callable returning a fresh ``gageo.metrics.GeoLocMetrics``); nothing is built
from config here. It owns the training loop details of the paper: AdamW over the network's three
learning-rate groups, a per-step linear warm-up then cosine decay over the official schedule length
(``official_schedule_length``; or clamped at 0 over the true number of optimizer steps), one training
prompt type per micro-batch drawn from (seed, global step) so that every DDP rank
uses the same type at each step (the official ``random`` draw after ``set_seed(42)`` in every process),
the MoCo masks passed only when the criterion uses the contrastive term, a non-finite guard (a
non-finite loss or gradient skips the step; too many in a row stop the run naming the batch's sample
ids), deterministic per-step RNG seeding (so a resumed run draws the same dropout masks), validation per
setup with one prompt type (``val/d2s/acc50``) and testing on each (split, setup) and each prompt type
with the encoder features computed once per batch, beside a mean-box baseline row.

Validation follows the official ``train.py``: the forward runs under the trainer's precision (autocast,
as ``accelerator.autocast()``), returns the deep-supervision outputs and receives the contrastive masks,
so ``val/loss`` is the full criterion (final + weighted intermediate + contrastive terms), and the MoCo
head updates its key encoder and queue on validation batches (the network's
``official_contrastive_eval_update`` quirk). The test phase follows ``evaluate_cmaloc.py``: float32
weights and no autocast (``test_precision="32-true"``) whatever the training precision;
``test_precision="trainer"`` evaluates under the trainer's precision instead.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor, nn

from gageo.data.prompts import draw_prompt_type
from gageo.engine.validation import ConfigError
from gageo.utils.logging import get_logger

log = get_logger(__name__)

PROMPT_TYPES: tuple[str, ...] = ("point", "box", "mask")
LR_GROUPS: tuple[str, ...] = ("backbone", "new_tokens", "heads")
TEST_PRECISIONS: tuple[str, ...] = ("32-true", "trainer")
MOCO_PER_RANK_KEY = "gageo_moco_per_rank"
# criterion metric entries worth logging during training (no gradient; official names)
TRAIN_METRIC_ENTRIES = ("bbox_iou", "mask_iou", "pos_error", "rotation_error_deg")
MODEL_ROW = "GAGeo"
BASELINE_ROW = "mean-box"


class NonFiniteError(RuntimeError):
    """Raised when too many consecutive training steps had a non-finite loss or gradient."""


class WarmupCosine:
    """LR multiplier: linear warm-up over ``warmup_steps`` then cosine to 0 at ``total_steps``.

    Same formula as the official recipe (HF ``get_scheduler("cosine")``). A plain object (not a lambda)
    so that ``LambdaLR.state_dict`` stores it and a resumed run continues on the same curve. Past
    ``total_steps`` the multiplier stays 0 with ``clamp``; without it the cosine goes on (HF's formula,
    which rises again: what the official run does in the steps its floor-based schedule length misses).
    """

    def __init__(self, warmup_steps: int, total_steps: int, clamp: bool = True) -> None:
        self.warmup_steps = int(warmup_steps)
        self.total_steps = int(total_steps)
        self.clamp = bool(clamp)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return float(step) / float(max(1, self.warmup_steps))
        progress = (step - self.warmup_steps) / float(max(1, self.total_steps - self.warmup_steps))
        if self.clamp:
            progress = min(1.0, progress)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))


def setup_of(loader_name: str) -> str:
    """``"seen/d2s"`` -> ``"d2s"``; ``"d2s"`` -> ``"d2s"``."""
    return loader_name.rsplit("/", 1)[-1]


def split_of(loader_name: str) -> str:
    """``"seen/d2s"`` -> ``"seen"``; a name without a split is ``"val"``."""
    return loader_name.rsplit("/", 1)[0] if "/" in loader_name else "val"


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


class GAGeoLitModule(pl.LightningModule):
    """Trains / evaluates a GAGeo network with the paper's recipe.

    Args:
        net: the network; ``forward(inputs) -> outputs``, ``encode``, ``param_groups`` (see contracts §2).
        criterion: ``criterion(outputs, batch) -> {"loss", terms..., metric entries...}`` with
            ``uses_contrastive``.
        metrics: factory returning a fresh ``GeoLocMetrics`` (one per split x setup x prompt).
        optimizer: ``lr_backbone``, ``lr_new_tokens``, ``lr_heads``, ``weight_decay``, ``betas``; opt-in
            ``fused`` (torch's fused AdamW kernel: the same update to float rounding, faster on many small tensors).
        scheduler: ``warmup_epochs`` (may be fractional; converted to optimizer steps).
        val_prompt: prompt type used in validation (official: point).
        test_prompts: prompt types evaluated in test.
        max_consecutive_nonfinite: stop after this many consecutive skipped (non-finite) steps.
        compile: compile the network in place (keeps state_dict keys).
        weights: weight-file paths (recorded only; loading happens in ``gageo.engine.run``).
        seed: base seed of the per-step RNG seeding (dropout etc.) and of the per-step prompt-type draw.
        test_precision: ``"32-true"`` (official ``evaluate_cmaloc.py``: float32 weights, no autocast) or
            ``"trainer"`` (evaluate under the trainer's precision, e.g. bf16-mixed autocast).
        official_schedule_length: official quirk (default True): the LR schedule spans
            floor(batches per epoch / accumulation) x epochs optimizer steps, as the official
            ``steps_per_epoch = len(loader) // accumulation``, and the cosine goes on past that length
            (the epoch-end flush of a partial accumulation is an extra step, as with Accelerate). False:
            the true number of optimizer steps (Lightning's ``estimated_stepping_batches``), clamped at 0.
    """

    def __init__(
        self,
        net: nn.Module,
        criterion: nn.Module,
        metrics: Callable[[], Any],
        optimizer: Mapping[str, Any] | None = None,
        scheduler: Mapping[str, Any] | None = None,
        val_prompt: str = "point",
        test_prompts: Sequence[str] = PROMPT_TYPES,
        max_consecutive_nonfinite: int = 5,
        compile: bool = False,
        weights: Mapping[str, Any] | None = None,
        seed: int = 42,
        test_precision: str = "32-true",
        official_schedule_length: bool = True,
    ) -> None:
        super().__init__()
        if test_precision not in TEST_PRECISIONS:
            raise ValueError(f"model.test_precision: {test_precision!r} is not one of {TEST_PRECISIONS}")
        for p in [val_prompt, *test_prompts]:
            if p not in PROMPT_TYPES:
                raise ValueError(f"model.val_prompt / model.test_prompts: unknown prompt type {p!r}; "
                                 f"expected one of {PROMPT_TYPES}")
        self.net = net
        self.criterion = criterion
        self.metrics_factory = metrics
        self.optimizer_cfg = dict(optimizer or {})
        self.scheduler_cfg = dict(scheduler or {})
        self.val_prompt = val_prompt
        self.test_prompts = tuple(test_prompts)
        self.max_consecutive_nonfinite = int(max_consecutive_nonfinite)
        self.compile_net = bool(compile)
        self.seed = int(seed)
        self.test_precision = test_precision
        self.official_schedule_length = bool(official_schedule_length)
        self.save_hyperparameters(ignore=["net", "criterion", "metrics"], logger=False)
        if self.uses_contrastive and getattr(net, "contrastive_head", True) is None:
            # the criterion would otherwise skip the term on every batch, silently
            raise ValueError("the criterion's contrastive term is on (use_contrastive_loss and its weight) but the "
                             "network has no contrastive head (built with contrastive=false): turn one of them off")

        # set by gageo.engine.run: the resolved run config, embedded in every checkpoint
        self.run_config: dict | None = None
        self.mean_box: Tensor | None = None
        self.image_size: int | None = None
        self.val_names: list[str] = []
        self.test_names: list[str] = []
        # loader name -> prompt types its batches support (datamodule.loader_prompt_types)
        self.loader_prompts: dict[str, tuple[str, ...]] = {}
        self.val_metrics = nn.ModuleDict()
        self.test_metrics = nn.ModuleDict()
        # non-finite guard state (saved in checkpoints)
        self.nonfinite_total = 0
        self.nonfinite_consecutive = 0
        self._last_batch_ids: list = []
        self._step_loss_finite = True
        self._nonfinite_ids: list = []
        # results of the last test epoch: list of row dicts (model, split, setup, prompt, metrics...)
        self.test_rows: list[dict[str, Any]] = []
        self._val_losses: list[Tensor] = []
        self._test_precision_logged = False
        self._moco_per_rank: Mapping[str, Tensor] | None = None

    # ------------------------------------------------------------------ set-up
    def setup(self, stage: str) -> None:
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is not None:
            if stage in ("fit", "validate"):
                self.val_names = list(getattr(dm, "val_loader_names", []) or [])
            if stage == "test":
                self.test_names = list(getattr(dm, "test_loader_names", []) or [])
                if hasattr(dm, "mean_train_box"):
                    try:
                        self.mean_box = torch.as_tensor(dm.mean_train_box(), dtype=torch.float32)
                    except (FileNotFoundError, ValueError) as err:  # e.g. an eval-only dataset
                        log.warning(f"no mean-box baseline row: {err}")
            self.image_size = int(getattr(dm, "image_size", 0) or 0) or self.image_size
            self.loader_prompts.update({k: tuple(v) for k, v in (getattr(dm, "loader_prompt_types", {}) or {}).items()})
        for name in self.val_names:
            supported = self.loader_prompts.get(name, PROMPT_TYPES)
            if self.val_prompt not in supported:
                raise ConfigError(f"model.val_prompt={self.val_prompt!r}: validation loader {name!r} only provides "
                                  f"{list(supported)} prompts")
            key = self._key(name)
            if key not in self.val_metrics:
                self.val_metrics[key] = self.metrics_factory()
        if stage == "test":
            for name in self.test_names:
                for prompt in self.prompts_for(name):
                    key = self._key(name, prompt)
                    if key not in self.test_metrics:
                        self.test_metrics[key] = self.metrics_factory()
                if self.mean_box is not None:
                    key = self._key(name, "baseline")
                    if key not in self.test_metrics:
                        self.test_metrics[key] = self.metrics_factory()
        if self.compile_net and stage == "fit":
            self.net.compile()

    def prompts_for(self, loader_name: str) -> tuple[str, ...]:
        """Test prompt types that the loader's batches support (triplets: point only)."""
        supported = self.loader_prompts.get(loader_name, PROMPT_TYPES)
        return tuple(p for p in self.test_prompts if p in supported)

    @staticmethod
    def _key(*parts: str) -> str:
        # ModuleDict keys cannot contain "."; "/" is fine but keep keys simple
        return "__".join(p.replace("/", "_") for p in parts)

    # ------------------------------------------------------------------ forward helpers
    def net_inputs(self, batch: Mapping[str, Any], prompt_type: str, with_contrastive: bool = False,
                   encoder_features: Any = None) -> dict[str, Any]:
        """The network's input dict for one prompt type (contracts §2)."""
        inputs: dict[str, Any] = {
            "query_image": batch["query_image"],
            "reference_image": batch["reference_image"],
            "prompt_type": prompt_type,
        }
        for key in ("prompt_point", "prompt_box", "prompt_mask"):
            if key in batch:
                inputs[key] = batch[key]
        if encoder_features is not None:
            inputs["encoder_features"] = encoder_features
        if with_contrastive:
            inputs["contrastive_query_mask"] = batch["prompt_mask"]
            inputs["contrastive_reference_mask"] = batch["target_mask"]
        return inputs

    def forward(self, batch: Mapping[str, Any], prompt_type: str = "point") -> dict[str, Any]:
        return self.net(self.net_inputs(batch, prompt_type))

    def _require_contrastive(self, outputs: Mapping[str, Any]) -> None:
        """The criterion skips a missing ``contrastive_loss`` (batches without masks); where the masks were
        given and the term is on, a network that returned none is an error, not a silently lighter loss."""
        if self.uses_contrastive and "contrastive_loss" not in outputs:
            raise RuntimeError("the criterion's contrastive term is on but the network returned no "
                               "'contrastive_loss' for a batch with contrastive masks (no contrastive head?)")

    @property
    def uses_contrastive(self) -> bool:
        return bool(getattr(self.criterion, "uses_contrastive", False))

    # ------------------------------------------------------------------ training
    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        # Seed every step from (seed, rank, global step, micro-batch): a run resumed from any checkpoint
        # draws the same random numbers (dropout) as an uninterrupted one, without RNG bookkeeping.
        step_seed = (self.seed * 1_000_003 + self.global_rank * 7919 + self.global_step * 104_729
                     + batch_idx) % (2**63 - 1)
        torch.manual_seed(step_seed)
        random.seed(step_seed)
        np.random.seed(step_seed % (2**32))

    def step_prompt_type(self, batch_idx: int) -> str:
        """The training prompt type of this micro-batch: a uniform draw from (seed, optimizer step,
        micro-batch within the accumulation), the same on every rank and on a resumed run."""
        accumulation = int(getattr(self._trainer, "accumulate_grad_batches", 1) or 1) if self._trainer else 1
        return draw_prompt_type(self.seed, [f"step/{self.global_step}/{batch_idx % accumulation}"])

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        # a fixed type (prompt=point|box|mask) or a per-batch draw (data.prompt_draw=batch) comes with the
        # batch; otherwise the type is drawn per step, shared by the ranks (official)
        prompt_type = batch.get("prompt_type") or self.step_prompt_type(batch_idx)
        self._last_batch_ids = list(batch.get("meta", {}).get("id", []))
        bs = batch["query_image"].shape[0]
        bad_inputs = [k for k, v in batch.items()
                      if isinstance(v, Tensor) and v.is_floating_point() and not torch.isfinite(v).all()]
        if bad_inputs:  # e.g. a corrupt image: never run the network on it (SVDs would raise)
            loss = torch.full((), float("nan"), device=self.device)
            what = f"input ({', '.join(bad_inputs)})"
        else:
            outputs = self.net(self.net_inputs(batch, prompt_type, with_contrastive=self.uses_contrastive))
            self._require_contrastive(outputs)
            losses = self.criterion(outputs, batch)
            loss = losses["loss"]
            what = "loss"
        if not torch.isfinite(loss).all():
            self._step_loss_finite = False
            self._record_nonfinite(what, float(loss.detach().float().cpu()))
            # a zero loss connected to every trainable parameter: backward gives zero gradients (DDP-safe)
            return sum((p.sum() * 0.0 for p in self.parameters() if p.requires_grad), torch.zeros((), device=self.device))
        else:
            self._step_loss_finite = True
            logged = {f"train/{k}": v.detach() for k, v in losses.items()
                      if isinstance(v, Tensor) and v.numel() == 1
                      and (k.startswith(("loss_", "inter_")) or k in TRAIN_METRIC_ENTRIES)}
            self.log_dict(logged, on_step=False, on_epoch=True, batch_size=bs, prog_bar=False)
            self.log("train/loss", loss.detach(), on_step=True, on_epoch=True, batch_size=bs, prog_bar=True)
        return loss

    def _record_nonfinite(self, what: str, value: float) -> None:
        self.nonfinite_total += 1
        self.nonfinite_consecutive += 1
        self._nonfinite_ids.extend(self._last_batch_ids)
        log.warning(f"non-finite {what} ({value}) at global step {self.global_step}; step skipped "
                    f"(sample ids {self._last_batch_ids}); {self.nonfinite_consecutive} in a row, "
                    f"{self.nonfinite_total} in total")
        if self.nonfinite_consecutive >= self.max_consecutive_nonfinite:
            raise NonFiniteError(
                f"{self.nonfinite_consecutive} consecutive training steps had a non-finite {what} "
                f"(limit model.max_consecutive_nonfinite={self.max_consecutive_nonfinite}); stopping. "
                f"Sample ids of those batches: {self._nonfinite_ids}"
            )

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
            finite = gradients_finite([p for group in optimizer.param_groups for p in group["params"]])
        if not finite:
            for group in optimizer.param_groups:
                for p in group["params"]:
                    p.grad = None  # AdamW skips parameters without gradient: the step is a no-op
            if self._step_loss_finite:
                self._record_nonfinite("gradient", float("nan"))
        elif self._step_loss_finite:
            self.nonfinite_consecutive = 0
            self._nonfinite_ids = []
        self.log("train/nonfinite_steps", float(self.nonfinite_total), on_step=True, on_epoch=False)

    # ------------------------------------------------------------------ optimizers
    def configure_optimizers(self) -> dict[str, Any]:
        cfg = self.optimizer_cfg
        groups = self.net.param_groups()
        unknown = set(groups) - set(LR_GROUPS)
        if unknown:
            raise ValueError(f"net.param_groups() returned unknown groups {sorted(unknown)}; expected {LR_GROUPS}")
        param_groups = []
        for name in LR_GROUPS:
            params = [p for p in groups.get(name, []) if p.requires_grad]
            if params:
                param_groups.append({"params": params, "lr": float(cfg.get(f"lr_{name}", 1e-4)), "name": name})
        if not param_groups:
            raise ValueError("the network has no trainable parameters (net.param_groups() is empty)")
        # opt-in ``fused: true``: torch's fused AdamW kernel (one pass over all parameters, ~7x faster on the
        # tiny preset's 377 small tensors on a CPU; the same update to float rounding). Default: torch's
        # per-tensor loop (on a CPU ``foreach`` is slower still: torch has no CPU foreach kernels).
        fused = bool(cfg.get("fused", False))
        optimizer = torch.optim.AdamW(
            param_groups,
            lr=param_groups[0]["lr"],
            weight_decay=float(cfg.get("weight_decay", 1e-4)),
            betas=tuple(cfg.get("betas", (0.9, 0.999))),
            **({"fused": True} if fused else {}),
        )
        warmup_steps, total_steps, clamp = self.schedule_steps()
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(warmup_steps, total_steps, clamp))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    def schedule_steps(self) -> tuple[int, int, bool]:
        """(warm-up steps, schedule length, clamp) of the LR schedule for this trainer."""
        trainer = self.trainer
        estimated = max(1, int(trainer.estimated_stepping_batches))  # also sets up the train dataloader
        by_epochs = trainer.max_epochs is not None and trainer.max_epochs > 0 and trainer.max_steps in (None, -1)
        max_epochs = trainer.max_epochs if by_epochs else 1
        warmup_epochs = float(self.scheduler_cfg.get("warmup_epochs", 0))
        batches = trainer.num_training_batches
        if self.official_schedule_length and by_epochs and math.isfinite(batches):
            steps_per_epoch = max(1, int(batches) // max(1, int(trainer.accumulate_grad_batches)))
            total_steps = steps_per_epoch * max_epochs
            warmup_steps = round(steps_per_epoch * warmup_epochs)
            return max(0, min(total_steps - 1, warmup_steps)), total_steps, False
        total_steps = estimated
        warmup_steps = min(total_steps - 1, round(total_steps * warmup_epochs / max_epochs)) if warmup_epochs else 0
        return max(0, warmup_steps), total_steps, True

    # ------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        self._val_losses = []

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        name = self.val_names[dataloader_idx] if dataloader_idx < len(self.val_names) else f"val{dataloader_idx}"
        # official validate(): the intermediate outputs and the contrastive masks too, so val/loss is the
        # full training objective (and the MoCo head updates on these batches, as the official head does)
        # (ground->drone triplets carry no masks: no contrastive term there)
        with_masks = "prompt_mask" in batch and "target_mask" in batch
        inputs = self.net_inputs(batch, self.val_prompt, with_contrastive=self.uses_contrastive and with_masks)
        outputs = self.net(inputs, return_aux=True)
        if self.uses_contrastive and with_masks:
            self._require_contrastive(outputs)
        losses = self.criterion(outputs, batch)
        bs = batch["query_image"].shape[0]
        loss = losses["loss"].detach()
        self._val_losses.append(torch.stack([loss.float() * bs, torch.tensor(float(bs), device=loss.device)]))
        key = self._key(name)
        if key not in self.val_metrics:  # a loader the datamodule did not announce in val_loader_names
            self.val_metrics[key] = self.metrics_factory().to(self.device)
            if name not in self.val_names:
                self.val_names.append(name)
        self.val_metrics[key].update(outputs, batch)

    def on_validation_epoch_end(self) -> None:
        # sample-weighted mean over every validation loader and rank (official: globally reduced); a rank
        # whose shards were empty still joins the reduction
        local = torch.stack(self._val_losses).sum(0) if self._val_losses else torch.zeros(2, device=self.device)
        total, count = self.trainer.strategy.reduce(local, reduce_op="sum")
        if count > 0:
            self.log("val/loss", total / count, prog_bar=True, sync_dist=True)
        names = [n for n in self.val_names if self._key(n) in self.val_metrics]
        updated = self._updated_on_any_rank([self.val_metrics[self._key(n)] for n in names])
        for name, has_updates in zip(names, updated):
            metric = self.val_metrics[self._key(name)]
            if not has_updates:
                continue
            values = metric.compute()
            # val/d2s/acc50 with one validation split (official); val/<split>/d2s/acc50 with several
            several = len({split_of(n) for n in self.val_names}) > 1
            tag = name if several else setup_of(name)
            for mname, value in values.items():
                if "/" in mname:  # per-group entries stay in test tables
                    continue
                self.log(f"val/{tag}/{mname}", float(value), prog_bar=(mname == "acc50"), sync_dist=True)
            metric.reset()

    # ------------------------------------------------------------------ test
    def on_test_epoch_start(self) -> None:
        for metric in self.test_metrics.values():
            metric.reset()
        self.test_rows = []
        self._test_precision_logged = False
        if self.test_precision == "32-true":
            low = sorted({str(p.dtype) for p in self.net.parameters() if p.dtype != torch.float32})
            if low:  # e.g. bf16 weights of a DeepSpeed run: the official evaluator runs a float32 model
                log.info(f"test phase: casting the network from {low} to float32 (test_precision=32-true)")
                self.net.float()

    def test_step(self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        if self.test_precision == "trainer":
            self._test_step(batch, dataloader_idx)
            return
        # float32 and no autocast, as the official evaluator, inside the trainer's precision context
        batch = {k: v.float() if isinstance(v, Tensor) and v.is_floating_point() else v for k, v in batch.items()}
        with torch.autocast(self.device.type, enabled=False):
            self._test_step(batch, dataloader_idx)

    def _test_step(self, batch: Mapping[str, Any], dataloader_idx: int) -> None:
        name = self.test_names[dataloader_idx] if dataloader_idx < len(self.test_names) else f"test{dataloader_idx}"
        features = self.net.encode(batch["query_image"], batch["reference_image"]) if hasattr(self.net, "encode") else None
        for prompt in self.prompts_for(name):
            outputs = self.net(self.net_inputs(batch, prompt, encoder_features=features))
            if not self._test_precision_logged:
                self._test_precision_logged = True
                weights = sorted({str(p.dtype).removeprefix("torch.") for p in self.net.parameters()})
                log.info(f"test forward: autocast={torch.is_autocast_enabled(self.device.type)}, "
                         f"weights {'/'.join(weights)}, boxes {str(outputs['pred_boxes'].dtype).removeprefix('torch.')} "
                         f"(test_precision={self.test_precision})")
            self.test_metrics[self._key(name, prompt)].update(outputs, batch)
        if self.mean_box is not None:
            size = int(batch["reference_image"].shape[-1])
            self.test_metrics[self._key(name, "baseline")].update(mean_box_outputs(self.mean_box, batch, size), batch)

    def on_test_epoch_end(self) -> None:
        rows: list[dict[str, Any]] = []
        for name in self.test_names:
            split, setup = split_of(name), setup_of(name)
            entries = [(MODEL_ROW, p, self._key(name, p)) for p in self.prompts_for(name)]
            if self.mean_box is not None:
                entries.append((BASELINE_ROW, "-", self._key(name, "baseline")))
            updated = self._updated_on_any_rank([self.test_metrics[key] for _, _, key in entries])
            for (model_name, prompt, key), has_updates in zip(entries, updated):
                metric = self.test_metrics[key]
                if not has_updates:
                    continue
                values = {k: float(v) for k, v in metric.compute().items()}
                rows.append({"model": model_name, "split": split, "setup": setup, "prompt": prompt, "metrics": values})
                tag = "baseline" if model_name == BASELINE_ROW else prompt
                for mname, value in values.items():
                    if "/" not in mname:
                        self.log(f"test/{split}/{setup}/{tag}/{mname}", value, sync_dist=True)
        self.test_rows = rows

    def _updated_on_any_rank(self, metrics: Sequence[Any]) -> list[bool]:
        """Whether each metric saw an update on any rank. ``compute()`` synchronises across ranks, so all
        ranks must take the same decision even when uneven evaluation shards leave one rank without a
        batch of some loader: one all-reduce of the per-process update counts."""
        counts = torch.tensor([_update_count(m) for m in metrics], dtype=torch.int64, device=self.device)
        trainer = self._trainer
        if trainer is not None and trainer.world_size > 1 and len(metrics) > 0:
            counts = trainer.strategy.reduce(counts, reduce_op="sum")
        return [bool(c > 0) for c in counts.tolist()]

    # ------------------------------------------------------------------ checkpoints
    @classmethod
    def load_from_checkpoint(cls, checkpoint_path: Any, map_location: Any = "cpu", hparams_file: Any = None,
                             strict: bool | None = None, weights_only: bool | None = None,
                             allow_pickle: bool = False, **kwargs: Any) -> GAGeoLitModule:
        """Rebuild the module a gageo checkpoint (or run folder) describes: network, criterion and metrics
        are built from the run config embedded under ``gageo_config`` (they are objects, not
        hyper-parameters), then the weights load strictly; read with ``weights_only=True`` unless
        ``allow_pickle``. Returned in eval mode, on the CPU unless ``map_location`` says otherwise."""
        if hparams_file is not None or kwargs or strict is False:
            raise TypeError("GAGeoLitModule.load_from_checkpoint rebuilds from the embedded run config; it takes "
                            "no hparams_file, overrides or strict=False (edit the config and train instead)")
        from gageo.engine.run import load_model  # the engine builds modules from configs

        model = load_model(checkpoint_path, map_location=map_location,
                           allow_pickle=bool(allow_pickle or weights_only is False))
        if map_location not in (None, "cpu"):
            model.to(map_location)
        return model

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self.run_config is not None:
            checkpoint["gageo_config"] = self.run_config
        checkpoint["gageo_nonfinite"] = {"total": self.nonfinite_total, "consecutive": self.nonfinite_consecutive}
        # Under DDP each rank keeps its own MoCo queue (broadcast_buffers=False, official); the state dict
        # holds rank 0's only, so every rank's queue and pointer are saved beside it (this hook runs on all
        # ranks before rank 0 writes) and each rank gets its own back on resume.
        head = getattr(self.net, "contrastive_head", None)
        if head is not None and self._trainer is not None and self.trainer.world_size > 1:
            gathered = self.all_gather({"queue": head.queue, "queue_ptr": head.queue_ptr})
            checkpoint[MOCO_PER_RANK_KEY] = {k: v.detach().cpu() for k, v in gathered.items()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get("gageo_nonfinite", {})
        self.nonfinite_total = int(state.get("total", 0))
        self.nonfinite_consecutive = int(state.get("consecutive", 0))
        # applied in on_train_start, after Lightning has loaded the state dict (rank 0's queue)
        self._moco_per_rank = checkpoint.get(MOCO_PER_RANK_KEY)

    def on_train_start(self) -> None:
        if self._moco_per_rank is not None:
            self.restore_rank_moco_state(self._moco_per_rank, self.global_rank, self.trainer.world_size)
            self._moco_per_rank = None

    def restore_rank_moco_state(self, per_rank: Mapping[str, Tensor], rank: int, world_size: int) -> None:
        """Put rank ``rank``'s saved MoCo queue and pointer back into the contrastive head."""
        head = getattr(self.net, "contrastive_head", None)
        if head is None:
            return
        saved = int(per_rank["queue"].shape[0])
        if saved != world_size:
            log.warning(f"the checkpoint holds the MoCo queues of {saved} ranks, this run has {world_size}: "
                        "every rank resumes with rank 0's queue")
            return
        head.queue.copy_(per_rank["queue"][rank].to(head.queue.device, head.queue.dtype))
        head.queue_ptr.copy_(per_rank["queue_ptr"][rank].to(head.queue_ptr.device))


def gradients_finite(params: Sequence[Tensor]) -> bool:
    """Whether every gradient of ``params`` (``None`` skipped) is finite, in a few large ops and one host
    sync: a NaN or an infinity anywhere makes the sum of all gradient entries non-finite, so a finite sum
    answers True at once; only a non-finite sum (a non-finite entry, or finite entries whose sum overflows)
    is checked entry by entry, so the answer is exactly the per-tensor ``isfinite`` check's."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return True
    dense = [g.reshape(-1) for g in grads if not g.is_sparse]
    if len(dense) == len(grads) and bool(torch.cat(dense).sum().isfinite()):
        return True
    return all(bool(torch.isfinite(g.coalesce().values() if g.is_sparse else g).all()) for g in grads)


def _update_count(metric: Any) -> int:
    """How many updates a torchmetrics Metric saw in this process (1 for objects that do not count)."""
    count = getattr(metric, "_update_count", None)
    return int(count) if count is not None else 1
