"""Exact mid-epoch resume, engine side: the callback that re-creates a training iterator made too early.

The data module owns the resumable training loader (``gageo.data.resumable_loader.ResumableDataLoader``,
returned by ``GeoLocDataModule.train_dataloader``): it pins the epoch, skips the batches an interrupted
run already trained on and seeds every sample, reading the restored loop progress of the trainer the
data module is attached to. ``ExactResumeCallback`` covers the one ordering problem left: Lightning may
create the training iterator before the checkpoint's loop state is restored (``estimated_stepping_batches``
in ``configure_optimizers`` iterates the loader early); the callback then makes a fresh one at
``on_train_start``, so that the resumed epoch continues with the right order and the right batch.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch import Callback

from gageo.data.resumable_loader import ResumableDataLoader


class ExactResumeCallback(Callback):
    """Re-creates the training iterator at ``on_train_start`` when it was created before the checkpoint
    was restored, i.e. when a ``ResumableDataLoader``'s last iterator does not start where the restored
    progress says."""

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        fetcher = getattr(trainer.fit_loop, "_data_fetcher", None)
        combined = getattr(trainer.fit_loop, "_combined_loader", None)
        if fetcher is None or combined is None:
            return
        loaders = [dl for dl in combined.flattened if isinstance(dl, ResumableDataLoader)]
        if any(dl.progress is not None and dl.iterated_at != dl.progress() for dl in loaders):
            iter(fetcher)
