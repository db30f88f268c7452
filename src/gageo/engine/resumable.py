"""Exact mid-epoch resume, engine side: the callback that re-creates a training iterator made too early.

The data module owns the resumable training loader (``gageo.data.resumable_loader.ResumableDataLoader``,
returned by ``GeoLocDataModule.train_dataloader``): it pins the epoch, skips the batches an interrupted
run already trained on and seeds every sample, reading the restored loop progress of the trainer the
data module is attached to. ``ExactResumeCallback`` covers the one ordering problem left: Lightning may
create the training iterator before the checkpoint's loop state is restored (``estimated_stepping_batches``
in ``configure_optimizers`` iterates the loader early); the callback then makes a fresh one at
``on_train_start``, so that the resumed epoch continues with the right order and the right batch.

It also carries the fit's metrics across a restart: every checkpoint holds the ``train/*`` / ``val/*``
values the trainer had when it was written (``FIT_METRICS_KEY``), and a resumed fit that logs fewer of them
gets the recorded ones back at ``on_fit_end``. A job killed after its last training epoch (in its test
phase, say) resumes from a ``last.ckpt`` with nothing left to fit: without this its metrics, its
``metrics.json`` and what ``resume=true`` later returns for the finished job lacked every ``val/*`` value.
"""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch import Callback

from gageo.data.resumable_loader import ResumableDataLoader

FIT_METRICS_KEY = "gageo_fit_metrics"


def _fit_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """The scalar training / validation metrics of ``trainer.callback_metrics`` as plain floats."""
    out = {}
    for key, value in metrics.items():
        if not str(key).startswith(("train/", "val/")):
            continue
        if isinstance(value, torch.Tensor) and value.numel() == 1:
            out[str(key)] = float(value.detach().cpu())
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[str(key)] = float(value)
    return out


class ExactResumeCallback(Callback):
    """Re-creates the training iterator at ``on_train_start`` when it was created before the checkpoint
    was restored, i.e. when a ``ResumableDataLoader``'s last iterator does not start where the restored
    progress says; and puts the fit metrics a resumed checkpoint recorded back where the resumed fit did
    not log them again."""

    def __init__(self) -> None:
        self._recorded: dict[str, float] = {}

    def on_save_checkpoint(self, trainer: Any, pl_module: Any, checkpoint: dict[str, Any]) -> None:
        checkpoint[FIT_METRICS_KEY] = _fit_metrics(trainer.callback_metrics)

    def on_load_checkpoint(self, trainer: Any, pl_module: Any, checkpoint: dict[str, Any]) -> None:
        self._recorded = dict(checkpoint.get(FIT_METRICS_KEY) or {})

    def on_fit_end(self, trainer: Any, pl_module: Any) -> None:
        metrics = trainer.callback_metrics  # Lightning's own dict: what the train job reads after fit
        for key, value in self._recorded.items():
            metrics.setdefault(key, torch.tensor(float(value)))
        self._recorded = {}

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        fetcher = getattr(trainer.fit_loop, "_data_fetcher", None)
        combined = getattr(trainer.fit_loop, "_combined_loader", None)
        if fetcher is None or combined is None:
            return
        loaders = [dl for dl in combined.flattened if isinstance(dl, ResumableDataLoader)]
        if any(dl.progress is not None and dl.iterated_at != dl.progress() for dl in loaders):
            iter(fetcher)
