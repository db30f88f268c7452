"""A Lightning callback that saves qualitative grids of an evaluation (and optionally validation) run.

For every evaluation loader (one per split x setup: the module's ``eval_loader(stage, index)``) and every
prompt type it evaluates there (``eval_prompts``), ``QualitativeGridCallback`` keeps the first ``num_samples`` samples, renders them with
``gageo.viz.grid`` (query with prompt | reference with ground truth | reference with prediction) and writes
``<dirpath>/<stage>_<split>_<setup>_<prompt>.png`` (validation grids carry the epoch). When a
``TensorBoardLogger`` or a ``WandbLogger`` is attached, each grid is also logged as an image (tag / key
``qualitative/<stage>/<split>/<setup>/<prompt>``).

Outputs: when the step returns a dict (``{prompt: outputs}`` or one output dict), those are used; otherwise
(``GAGeoLitModule.test_step`` returns nothing) the callback runs the module's network itself without gradients,
only on the batches that still contribute samples, so the extra cost is bounded by ``num_samples`` per
loader and prompt. Add it to a run with the config snippet in the report / ``conf/callbacks``:
``_target_: gageo.viz.callback.QualitativeGridCallback``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lightning.pytorch as pl
import torch

from gageo.models.io import PROMPT_TYPES
from gageo.viz.grid import grid_rows_from_batch
from gageo.viz.overlay import qualitative_grid, save_png

if TYPE_CHECKING:
    from gageo.engine.lit_module import GAGeoLitModule

__all__ = ["QualitativeGridCallback"]


class QualitativeGridCallback(pl.Callback):
    """Save a qualitative grid per (loader, prompt type) at the end of test (and validation) epochs.

    Args:
        num_samples: samples per grid (per loader = split x setup, per prompt type).
        prompt_types: prompt types drawn; None = the module's ``test_prompts`` (test) / ``val_prompt`` (val).
        stages: any of ``"test"``, ``"val"``.
        dirpath: output folder; None = ``<trainer.default_root_dir>/qualitative``.
        cell: height in pixels of each cell.
        log_images: also log to every attached TensorBoard / W&B logger.
    """

    def __init__(self, num_samples: int = 8, prompt_types: Sequence[str] | None = None,
                 stages: Sequence[str] = ("test",), dirpath: str | None = None, cell: int = 192,
                 log_images: bool = True) -> None:
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"QualitativeGridCallback: num_samples must be >= 1, got {num_samples}")
        for p in prompt_types or ():
            if p not in PROMPT_TYPES:
                raise ValueError(f"QualitativeGridCallback: unknown prompt type {p!r}; expected one of {PROMPT_TYPES}")
        for s in stages:
            if s not in ("test", "val"):
                raise ValueError(f"QualitativeGridCallback: unknown stage {s!r}; expected 'test' or 'val'")
        self.num_samples = int(num_samples)
        self.prompt_types = tuple(prompt_types) if prompt_types else None
        self.stages = tuple(stages)
        self.dirpath = dirpath
        self.cell = int(cell)
        self.log_images = bool(log_images)
        self._rows: dict[tuple[str, str], list[dict[str, Any]]] = {}
        self.written: list[Path] = []

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _outputs_for(pl_module: GAGeoLitModule, batch: Mapping[str, Any], prompt: str, step_outputs: Any):
        if isinstance(step_outputs, Mapping):
            if isinstance(step_outputs.get(prompt), Mapping):
                return step_outputs[prompt]
            if "pred_boxes" in step_outputs and step_outputs.get("prompt_type", prompt) == prompt:
                return step_outputs
        with torch.no_grad():
            return pl_module.net(pl_module.net_inputs(batch, prompt), return_aux=False)

    def _collect(self, stage: str, pl_module: GAGeoLitModule, outputs: Any, batch: Any,
                 dataloader_idx: int) -> None:
        loader = pl_module.eval_loader(stage, dataloader_idx)
        # the prompt types evaluated on this loader (only those its batches carry: triplet / CVOGL: point)
        prompts = pl_module.eval_prompts(stage, loader)
        if self.prompt_types:
            prompts = tuple(p for p in self.prompt_types if p in loader.prompt_types)
        for prompt in prompts:
            rows = self._rows.setdefault((loader.name, prompt), [])
            missing = self.num_samples - len(rows)
            if missing <= 0:
                continue
            out = self._outputs_for(pl_module, batch, prompt, outputs)
            rows.extend(grid_rows_from_batch(batch, out, missing, prompt))

    def _write(self, stage: str, trainer: pl.Trainer) -> None:
        rows_by_key, self._rows = self._rows, {}
        if not trainer.is_global_zero or not rows_by_key:
            return
        folder = Path(self.dirpath) if self.dirpath else Path(trainer.default_root_dir) / "qualitative"
        epoch = f"_epoch{trainer.current_epoch:03d}" if stage == "val" else ""
        for (name, prompt), rows in rows_by_key.items():
            if not rows:
                continue
            grid = qualitative_grid(rows, cell=self.cell)
            path = folder / f"{stage}{epoch}_{name.replace('/', '_')}_{prompt}.png"
            save_png(path, grid)
            self.written.append(path)
            if self.log_images:
                self._log_image(trainer, f"qualitative/{stage}/{name}/{prompt}", grid)

    @staticmethod
    def _log_image(trainer: pl.Trainer, tag: str, grid) -> None:
        from lightning.pytorch.loggers import TensorBoardLogger

        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.experiment.add_image(tag, grid, global_step=trainer.global_step, dataformats="HWC")
            elif type(logger).__name__ == "WandbLogger":  # by name: wandb is an optional extra
                logger.log_image(key=tag, images=[grid], step=trainer.global_step, caption=[tag])

    # ------------------------------------------------------------------ hooks
    def on_test_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._rows = {}

    def on_test_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                          batch_idx: int, dataloader_idx: int = 0) -> None:
        if "test" in self.stages:
            self._collect("test", pl_module, outputs, batch, dataloader_idx)

    def on_test_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if "test" in self.stages:
            self._write("test", trainer)

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._rows = {}

    def on_validation_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any,
                                batch: Any, batch_idx: int, dataloader_idx: int = 0) -> None:
        if "val" in self.stages and not trainer.sanity_checking:
            self._collect("val", pl_module, outputs, batch, dataloader_idx)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if "val" in self.stages and not trainer.sanity_checking:
            self._write("val", trainer)
