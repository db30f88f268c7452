"""Exact mid-epoch resume of the training data stream.

``ResumableDataLoader`` rebuilds a training ``DataLoader`` (same dataset, sampler, batch size, collate,
workers) so that (1) the sampler's epoch is pinned to the trainer's epoch every time an iterator is
created (the epoch's order is a function of the seed and the epoch only), (2) after a restart from a
mid-epoch checkpoint the batches the interrupted run already trained on are skipped at the index level
(no image is decoded for them), and (3) every sample is loaded under its own RNG seed, a function of
(seed, epoch, index), so random crops do not depend on the global RNG, on worker count or on what ran
before. Lightning restores the loop progress (batches done in the epoch) from the checkpoint; the loader
reads it through ``progress`` when an iterator is created. ``wrap_train_dataloader(datamodule, ...)``
installs it on a datamodule instance.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from lightning.pytorch import Callback
from torch.utils.data import DataLoader, Dataset, Sampler


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """A 63-bit seed of (seed, epoch, index) (no Python ``hash``: stable across processes)."""
    return (int(seed) * 0x9E3779B1 + int(epoch) * 0x85EBCA77 + int(index) * 0xC2B2AE3D) % (2**63 - 1)


class EpochTaggedSampler(Sampler):
    """Yields ``(epoch, index)`` pairs of a wrapped sampler whose epoch is pinned with ``set_epoch``;
    ``skip(n)`` drops the first ``n`` indices of the next iteration (a resumed, half-done epoch)."""

    def __init__(self, sampler: Sampler) -> None:
        self.sampler = sampler
        self.epoch = int(getattr(sampler, "epoch", 0))
        self._skip = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def skip(self, n: int) -> None:
        self._skip = max(0, int(n))

    def __len__(self) -> int:
        return len(self.sampler)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if hasattr(self.sampler, "set_epoch"):
            self.sampler.set_epoch(self.epoch)
        skip, self._skip = self._skip, 0
        epoch = self.epoch
        for position, index in enumerate(iter(self.sampler)):
            if position >= skip:
                yield (epoch, index)


class SeededDataset(Dataset):
    """Loads sample ``index`` of epoch ``epoch`` (given as a pair) under its own RNG seeds; the global
    RNG state is restored afterwards, so loading has no side effect on the training RNG."""

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getattr__(self, name: str) -> Any:
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def __getitem__(self, key: tuple[int, int] | int) -> Any:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        seed = sample_seed(self.seed, epoch, index)
        py_state, np_state = random.getstate(), np.random.get_state()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            random.seed(seed)
            np.random.seed(seed % (2**32))
            try:
                return self.dataset[index]
            finally:
                random.setstate(py_state)
                np.random.set_state(np_state)


class ResumableDataLoader(DataLoader):
    """A training DataLoader with epoch pinning, mid-epoch skipping and per-sample seeding (see module).

    ``progress()`` returns ``(epoch, batches_already_done_in_epoch)``; it is read on every ``iter()``.
    """

    def __init__(self, *args: Any, progress: Callable[[], tuple[int, int]] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.progress = progress
        self.iterated_at: tuple[int, int] | None = None  # (epoch, skipped batches) of the last iterator

    def __iter__(self):
        tagged = _find_tagged(self)
        if tagged is not None and self.progress is not None:
            epoch, done = self.progress()
            tagged.set_epoch(epoch)
            tagged.skip(done * (self.batch_size or 1))
            self.iterated_at = (epoch, done)
        return super().__iter__()

    # Lightning's stateful-loader protocol: the resume position itself comes from the restored loop
    # progress (``progress``), so the state is informational only.
    def state_dict(self) -> dict[str, Any]:
        return {"iterated_at": list(self.iterated_at) if self.iterated_at else None}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        del state_dict  # the position is re-derived from the trainer's progress on the next iter()

    @classmethod
    def from_loader(cls, loader: DataLoader, seed: int,
                    progress: Callable[[], tuple[int, int]] | None = None) -> ResumableDataLoader:
        if loader.batch_size is None or loader.sampler is None:
            raise TypeError("ResumableDataLoader needs a DataLoader with batch_size and a sampler "
                            "(no custom batch_sampler)")
        kwargs: dict[str, Any] = dict(
            batch_size=loader.batch_size,
            sampler=EpochTaggedSampler(loader.sampler),
            drop_last=loader.drop_last,
            collate_fn=loader.collate_fn,
            num_workers=loader.num_workers,
            pin_memory=loader.pin_memory,
            generator=loader.generator,
            worker_init_fn=loader.worker_init_fn,
        )
        if loader.num_workers > 0:
            kwargs.update(persistent_workers=loader.persistent_workers, prefetch_factor=loader.prefetch_factor)
        return cls(SeededDataset(loader.dataset, seed), progress=progress, **kwargs)


def _find_tagged(loader: DataLoader) -> EpochTaggedSampler | None:
    sampler = loader.sampler
    for _ in range(3):  # Lightning may wrap it (DistributedSamplerWrapper -> _DatasetSamplerWrapper)
        if isinstance(sampler, EpochTaggedSampler):
            return sampler
        sampler = getattr(sampler, "sampler", None) or getattr(getattr(sampler, "dataset", None), "_sampler", None)
    return None


def trainer_progress(trainer_ref: Callable[[], Any]) -> Callable[[], tuple[int, int]]:
    """``progress`` callable reading a Lightning Trainer: the current epoch, and when the fit loop is
    restarting from a mid-epoch checkpoint, the number of batches of that epoch already processed."""

    def progress() -> tuple[int, int]:
        trainer = trainer_ref()
        if trainer is None:
            return 0, 0
        fit_loop = trainer.fit_loop
        epoch = int(fit_loop.epoch_progress.current.processed)
        done = 0
        if fit_loop.restarting:
            done = int(fit_loop.epoch_loop.batch_progress.current.processed)
            if fit_loop.epoch_loop.restarted_on_last or done >= (fit_loop.max_batches or 0) > 0:
                done = 0
        return epoch, done

    return progress


class ExactResumeCallback(Callback):
    """Re-creates the training iterator at ``on_train_start`` when it was created before the checkpoint
    was restored (``estimated_stepping_batches`` in ``configure_optimizers`` iterates the loader early),
    so that the resumed epoch continues with the right order and the right batch."""

    def on_train_start(self, trainer: Any, pl_module: Any) -> None:
        fetcher = getattr(trainer.fit_loop, "_data_fetcher", None)
        combined = getattr(trainer.fit_loop, "_combined_loader", None)
        if fetcher is None or combined is None:
            return
        loaders = [dl for dl in combined.flattened if isinstance(dl, ResumableDataLoader)]
        if any(dl.progress is not None and dl.iterated_at != dl.progress() for dl in loaders):
            iter(fetcher)


def wrap_train_dataloader(datamodule: Any, seed: int, trainer_ref: Callable[[], Any]) -> None:
    """Make ``datamodule.train_dataloader()`` return a ``ResumableDataLoader`` (instance-level)."""
    original = datamodule.train_dataloader

    def train_dataloader() -> DataLoader:
        return ResumableDataLoader.from_loader(original(), seed, trainer_progress(trainer_ref))

    datamodule.train_dataloader = train_dataloader
