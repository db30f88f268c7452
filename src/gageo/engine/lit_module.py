"""GAGeoLitModule: the Lightning wrapper that trains, validates and tests a built GAGeo network.

It receives a built network, criterion and metrics factory (nothing is built from config here) and owns
the paper's loop: AdamW with the warm-up + cosine schedule (``engine.schedule``), one training prompt type
per micro-batch drawn from (seed, step) so every DDP rank uses the same one (the official seeded
``random`` draw), per-step RNG seeding (a resumed run draws the same numbers) and the step's logged terms
(``engine.train_step``), the MoCo masks only when the contrastive term is on, the non-finite guard
(``engine.nonfinite``), gradients freed right after each optimizer step (``engine.gradient_release``),
validation per setup with one prompt type, and tests on each evaluation loader and prompt type beside the
mean-box baseline (metric names and result rows: ``engine.eval_layout``).

Validation follows the official ``train.py``: the forward runs under the trainer's precision, returns the
deep-supervision outputs and gets the contrastive masks, so ``val/loss`` is the full criterion, and the MoCo
head updates on validation batches, one EMA step per official validation batch (``val_moco_updates``,
``engine.moco_validation``). The test phase follows ``evaluate_cmaloc.py``: float32 weights, no autocast
(``test_precision="32-true"``); ``test_precision="trainer"`` evaluates under the trainer's precision.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor, nn

from gageo.data.loaders import EvalLoader
from gageo.engine.baseline import mean_box_outputs, mean_target_box
from gageo.engine.distributed import updated_on_any_rank
from gageo.engine.eval_layout import (
    STAGES,
    check_val_prompt,
    loader_at,
    metric_key,
    supported_prompts,
    test_entries,
    test_log_entries,
    test_row,
    val_log_entries,
    validation_tag,
)
from gageo.engine.gradient_release import ReleaseGradientsAfterStep
from gageo.engine.loading import load_model
from gageo.engine.moco_state import MOCO_PER_RANK_KEY, gather_rank_queues, restore_rank_queue
from gageo.engine.moco_validation import ValidationMoCoSchedule
from gageo.engine.nonfinite import NonFiniteGuard, drop_nonfinite_gradients, non_finite_inputs
from gageo.engine.presence import (
    PresenceDiagnostics,
    presence_epoch_entries,
    presence_epoch_line,
    presence_on,
)
from gageo.engine.schedule import WarmupCosine, build_adamw, schedule_steps
from gageo.engine.train_step import draw_step_prompt_type, seed_step, step_log_entries
from gageo.models.io import PROMPT_TYPES, NetInputs, batch_net_inputs
from gageo.utils.logging import get_logger

log = get_logger(__name__)

TEST_PRECISIONS: tuple[str, ...] = ("32-true", "trainer")


class GAGeoLitModule(ReleaseGradientsAfterStep, pl.LightningModule):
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
        seed: base seed of the per-step RNG seeding (dropout etc.) and of the per-step prompt-type draw.
        test_precision: ``"32-true"`` (official ``evaluate_cmaloc.py``: float32 weights, no autocast) or
            ``"trainer"`` (evaluate under the trainer's precision, e.g. bf16-mixed autocast).
        official_schedule_length: official quirk (default True) of the LR schedule's length
            (``gageo.engine.schedule``).
        val_moco_updates / val_moco_batch_size: the MoCo EMA steps of a validation epoch, ``official`` (one
            per ``val_moco_batch_size`` samples, none in the sanity check) | ``per_batch``
            (``gageo.engine.moco_validation``).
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
        seed: int = 42,
        test_precision: str = "32-true",
        official_schedule_length: bool = True,
        val_moco_updates: str = "official",
        val_moco_batch_size: int | None = None,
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
        self.nonfinite = NonFiniteGuard(max_consecutive_nonfinite)
        self.compile_net = bool(compile)
        self.seed = int(seed)
        self.test_precision = test_precision
        self.official_schedule_length = bool(official_schedule_length)
        self.val_moco = ValidationMoCoSchedule(val_moco_updates, val_moco_batch_size)
        self.save_hyperparameters(ignore=["net", "criterion", "metrics"], logger=False)
        if self.uses_contrastive and getattr(net, "contrastive_head", True) is None:
            # the criterion would otherwise skip the term on every batch, silently
            raise ValueError("the criterion's terms include loss_contrastive but the network has no contrastive head "
                             "(built with contrastive=false): choose a loss without it or build the head")
        if hasattr(criterion, "bind_network"):
            criterion.bind_network(net)

        # set by gageo.engine.run: the resolved run config, embedded in every checkpoint
        self.run_config: dict | None = None
        self.mean_box: Tensor | None = None
        # the evaluation loaders of each stage, in dataloader order (from the datamodule's eval_loaders)
        self.eval_loaders: dict[str, list[EvalLoader]] = {stage: [] for stage in STAGES}
        self.val_metrics = nn.ModuleDict()
        self.test_metrics = nn.ModuleDict()
        self._last_batch_ids: list = []
        self._step_loss_finite = True
        # target-free training tiles (data.presence): per-epoch count and objectness on positives / negatives
        self.presence = PresenceDiagnostics()
        # results of the last test epoch: list of row dicts (model, split, setup, prompt, metrics...)
        self.test_rows: list[dict[str, Any]] = []
        self._val_losses: list[Tensor] = []
        self._test_precision_logged = False
        self._moco_per_rank: Mapping[str, Tensor] | None = None

    # ------------------------------------------------------------------ set-up
    def setup(self, stage: str) -> None:
        dm = self.trainer.datamodule if self._trainer is not None else None
        if dm is not None and hasattr(dm, "eval_loaders"):
            if stage in ("fit", "validate"):
                self.eval_loaders["val"] = list(dm.eval_loaders("validate"))
            if stage == "test":
                self.eval_loaders["test"] = list(dm.eval_loaders("test"))
                self.mean_box = self._mean_box(dm)
        for loader in self.eval_loaders["val"]:
            check_val_prompt(self.val_prompt, loader)
            key = metric_key(loader.name)
            if key not in self.val_metrics:
                self.val_metrics[key] = self.metrics_factory()
        if stage == "test":
            for loader in self.eval_loaders["test"]:
                for _, _, key in test_entries(loader, self.prompts_for(loader), self.mean_box is not None):
                    if key not in self.test_metrics:
                        self.test_metrics[key] = self.metrics_factory()
        if self.compile_net and stage == "fit":
            self.net.compile()

    @staticmethod
    def _mean_box(dm: Any) -> Tensor | None:
        try:
            box = mean_target_box(dm.baseline_dataset(), seed=dm.seed)
        except (FileNotFoundError, ValueError) as err:  # e.g. an eval-only dataset
            log.warning(f"no mean-box baseline row: {err}")
            return None
        return None if box is None else torch.as_tensor(box, dtype=torch.float32)

    def eval_loader(self, stage: str, dataloader_idx: int) -> EvalLoader:
        """The evaluation loader ``dataloader_idx`` of ``stage`` (``"val"`` | ``"test"``); a loader the
        datamodule did not announce gets a placeholder name (``val3``) and every prompt type."""
        return loader_at(self.eval_loaders[stage], stage, dataloader_idx)

    def prompts_for(self, loader: EvalLoader) -> tuple[str, ...]:
        """Test prompt types that the loader's batches support (triplets: point only)."""
        return supported_prompts(self.test_prompts, loader)

    def eval_prompts(self, stage: str, loader: EvalLoader) -> tuple[str, ...]:
        """Prompt types evaluated on ``loader`` in ``stage``: the validation prompt, or the test prompts."""
        return (self.val_prompt,) if stage == "val" else self.prompts_for(loader)

    def val_tag(self, loader: EvalLoader) -> str:
        """The prefix of a validation loader's logged metrics: ``val/<tag>/acc50`` with ``tag`` its setup
        (``d2s``) when there is one validation split (official), its name (``seen/d2s``) with several."""
        return validation_tag(loader, self.eval_loaders["val"])

    # ------------------------------------------------------------------ forward helpers
    def net_inputs(self, batch: Mapping[str, Any], prompt_type: str, with_contrastive: bool = False,
                   encoder_features: Any = None) -> NetInputs:
        """The network's inputs for one prompt type (``gageo.models.io.batch_net_inputs``)."""
        return batch_net_inputs(batch, prompt_type, encoder_features=encoder_features,
                                with_contrastive=with_contrastive)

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
        # a resumed run draws the same random numbers (dropout) as an uninterrupted one (engine.train_step)
        seed_step(self.seed, self.global_rank, self.global_step, batch_idx)

    def step_prompt_type(self, batch_idx: int) -> str:
        """The training prompt type of this micro-batch (``gageo.engine.train_step.draw_step_prompt_type``)."""
        accumulation = int(getattr(self._trainer, "accumulate_grad_batches", 1) or 1) if self._trainer else 1
        return draw_step_prompt_type(self.seed, self.global_step, batch_idx, accumulation)

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        # a fixed type (prompt=point|box|mask) or a per-batch draw (data.prompt_draw=batch) comes with the
        # batch; otherwise the type is drawn per step, shared by the ranks (official)
        prompt_type = batch.get("prompt_type") or self.step_prompt_type(batch_idx)
        self._last_batch_ids = list(batch.get("meta", {}).get("id", []))
        bs = batch["query_image"].shape[0]
        bad_inputs = non_finite_inputs(batch)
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
            # the loss terms over the batch; the metric entries over the samples that show their target
            # (target-free ones have no box to score)
            for entries, size in step_log_entries(losses, batch, bs):
                if entries:
                    self.log_dict(entries, on_step=False, on_epoch=True, batch_size=size, prog_bar=False)
            self.log("train/loss", loss.detach(), on_step=True, on_epoch=True, batch_size=bs, prog_bar=True)
            if self._presence_on(batch):
                self.presence.update(outputs["class_logits"], batch["has_target"])
        return loss

    def _presence_on(self, batch: Mapping[str, Any]) -> bool:
        """Whether this run trains with target-free tiles: the data module's ``presence`` is on, or (no
        data module) the batch holds a target-free sample."""
        settings = getattr(getattr(self._trainer, "datamodule", None), "presence", None) if self._trainer else None
        return presence_on(batch.get("has_target"), settings)

    def on_train_epoch_start(self) -> None:
        self.presence.reset()

    def on_train_epoch_end(self) -> None:
        summary = self.presence.summary()
        if not summary:
            return
        for name, value in presence_epoch_entries(summary).items():
            self.log(name, value, on_step=False, on_epoch=True)
        log.info(presence_epoch_line(self.current_epoch, summary))

    def _record_nonfinite(self, what: str, value: float) -> None:
        self.nonfinite.record(what, value, self.global_step, self._last_batch_ids)

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        # after backward (and accumulation), before clipping / the step. DeepSpeed: a loss-only guard (ZeRO
        # keeps the gradients in its own partitions, not in p.grad: checked on DeepSpeed 0.20.3), and
        # DeepSpeed itself skips a step with a non-finite gradient (bf16.check_grad_overflow).
        deepspeed = self._trainer is not None and isinstance(self.trainer.strategy, pl.strategies.DeepSpeedStrategy)
        if not deepspeed and drop_nonfinite_gradients(optimizer):
            if self._step_loss_finite:
                self._record_nonfinite("gradient", float("nan"))
        elif self._step_loss_finite:
            self.nonfinite.finite_step()
        self.log("train/nonfinite_steps", float(self.nonfinite.total), on_step=True, on_epoch=False)

    # ------------------------------------------------------------------ optimizers
    def configure_optimizers(self) -> dict[str, Any]:
        optimizer = build_adamw(self.net, self.optimizer_cfg)
        warmup_steps, total_steps, clamp = self.schedule_steps()
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(warmup_steps, total_steps, clamp))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    def schedule_steps(self) -> tuple[int, int, bool]:
        """(warm-up steps, schedule length, clamp) of the LR schedule for this trainer."""
        return schedule_steps(self.trainer, float(self.scheduler_cfg.get("warmup_epochs", 0)),
                              self.official_schedule_length)

    # ------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        self._val_losses = []
        self.val_moco.reset(getattr(self.trainer.datamodule, "batch_size", None) if self._trainer else None)

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        loader = self.eval_loader("val", dataloader_idx)
        # official validate(): the intermediate outputs and the contrastive masks too, so val/loss is the
        # full training objective (and the MoCo head updates on these batches, as the official head does)
        # (ground->drone triplets carry no masks: no contrastive term there)
        with_masks = "prompt_mask" in batch and "target_mask" in batch
        inputs = self.net_inputs(batch, self.val_prompt, with_contrastive=self.uses_contrastive and with_masks)
        if self.uses_contrastive and with_masks:  # as many EMA steps as the official loop makes
            sanity = self._trainer is not None and self.trainer.sanity_checking
            inputs.update(self.val_moco.inputs(int(batch["query_image"].shape[0]), sanity))
        outputs = self.net(inputs, return_aux=True)
        if self.uses_contrastive and with_masks:
            self._require_contrastive(outputs)
        losses = self.criterion(outputs, batch)
        bs = batch["query_image"].shape[0]
        loss = losses["loss"].detach()
        self._val_losses.append(torch.stack([loss.float() * bs, torch.tensor(float(bs), device=loss.device)]))
        key = metric_key(loader.name)
        if key not in self.val_metrics:  # a loader the datamodule did not announce in eval_loaders
            self.val_metrics[key] = self.metrics_factory().to(self.device)
            if loader not in self.eval_loaders["val"]:
                self.eval_loaders["val"].append(loader)
        self.val_metrics[key].update(outputs, batch)

    def on_validation_epoch_end(self) -> None:
        # sample-weighted mean over every validation loader and rank (official: globally reduced); a rank
        # whose shards were empty still joins the reduction
        local = torch.stack(self._val_losses).sum(0) if self._val_losses else torch.zeros(2, device=self.device)
        total, count = self.trainer.strategy.reduce(local, reduce_op="sum")
        if count > 0:
            self.log("val/loss", total / count, prog_bar=True, sync_dist=True)
        loaders = [x for x in self.eval_loaders["val"] if metric_key(x.name) in self.val_metrics]
        updated = self._updated_on_any_rank([self.val_metrics[metric_key(x.name)] for x in loaders])
        for loader, has_updates in zip(loaders, updated):
            metric = self.val_metrics[metric_key(loader.name)]
            if not has_updates:
                continue
            for name, value in val_log_entries(self.val_tag(loader), metric.compute()).items():
                self.log(name, value, prog_bar=name.endswith("/acc50"), sync_dist=True)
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
        loader = self.eval_loader("test", dataloader_idx)
        features = self.net.encode(batch["query_image"], batch["reference_image"]) if hasattr(self.net, "encode") else None
        for prompt in self.prompts_for(loader):
            outputs = self.net(self.net_inputs(batch, prompt, encoder_features=features))
            if not self._test_precision_logged:
                self._test_precision_logged = True
                weights = sorted({str(p.dtype).removeprefix("torch.") for p in self.net.parameters()})
                log.info(f"test forward: autocast={torch.is_autocast_enabled(self.device.type)}, "
                         f"weights {'/'.join(weights)}, boxes {str(outputs['pred_boxes'].dtype).removeprefix('torch.')} "
                         f"(test_precision={self.test_precision})")
            self.test_metrics[metric_key(loader.name, prompt)].update(outputs, batch)
        if self.mean_box is not None:
            size = int(batch["reference_image"].shape[-1])
            self.test_metrics[metric_key(loader.name, "baseline")].update(mean_box_outputs(self.mean_box, batch, size), batch)

    def on_test_epoch_end(self) -> None:
        rows: list[dict[str, Any]] = []
        for loader in self.eval_loaders["test"]:
            entries = test_entries(loader, self.prompts_for(loader), self.mean_box is not None)
            updated = self._updated_on_any_rank([self.test_metrics[key] for _, _, key in entries])
            for (model_name, prompt, key), has_updates in zip(entries, updated):
                if not has_updates:
                    continue
                rows.append(test_row(model_name, loader, prompt, self.test_metrics[key].compute()))
                for name, value in test_log_entries(rows[-1]).items():
                    self.log(name, value, sync_dist=True)
        self.test_rows = rows

    def _updated_on_any_rank(self, metrics: Sequence[Any]) -> list[bool]:
        trainer = self._trainer
        world = trainer.world_size if trainer is not None else 1
        return updated_on_any_rank(metrics, trainer.strategy if world > 1 else None, self.device)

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
        model = load_model(checkpoint_path, map_location=map_location,
                           allow_pickle=bool(allow_pickle or weights_only is False))
        if map_location not in (None, "cpu"):
            model.to(map_location)
        return model

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self.run_config is not None:
            checkpoint["gageo_config"] = self.run_config
        checkpoint["gageo_nonfinite"] = self.nonfinite.state_dict()
        head = getattr(self.net, "contrastive_head", None)
        if head is not None and self._trainer is not None and self.trainer.world_size > 1:
            checkpoint[MOCO_PER_RANK_KEY] = gather_rank_queues(self, head)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.nonfinite.load_state_dict(checkpoint.get("gageo_nonfinite", {}))
        # applied in on_train_start, after Lightning has loaded the state dict (rank 0's queue)
        self._moco_per_rank = checkpoint.get(MOCO_PER_RANK_KEY)

    def on_train_start(self) -> None:
        if self._moco_per_rank is not None:
            self.restore_rank_moco_state(self._moco_per_rank, self.global_rank, self.trainer.world_size)
            self._moco_per_rank = None

    def restore_rank_moco_state(self, per_rank: Mapping[str, Tensor], rank: int, world_size: int) -> None:
        """Put rank ``rank``'s saved MoCo queue and pointer back into the contrastive head."""
        restore_rank_queue(getattr(self.net, "contrastive_head", None), per_rank, rank, world_size)
