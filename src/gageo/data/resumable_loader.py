"""The resumable training loader: the data stream of training is a function of (seed, epoch, position) only.

``ResumableDataLoader`` is what ``GeoLocDataModule.train_dataloader`` returns: (1) the sampler's epoch is
pinned to the trainer's epoch every time an iterator is created (the epoch's order is a function of the
seed and the epoch only), (2) after a restart from a mid-epoch checkpoint the batches the interrupted run
already trained on are skipped at the index level (no image is decoded for them), and (3) every sample is
loaded under its own RNG seed, a function of (seed, epoch, index), so random crops do not depend on the
global RNG, on worker count or on what ran before. The position comes from the loop progress Lightning
restores from the checkpoint, read through ``progress`` (``trainer_progress``) when an iterator is
created; without a trainer (``progress`` returns None) each iterator is simply the sampler's next epoch.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

Progress = Callable[[], "tuple[int, int] | None"]


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """A 63-bit seed of (seed, epoch, index) (no Python ``hash``: stable across processes)."""
    return (int(seed) * 0x9E3779B1 + int(epoch) * 0x85EBCA77 + int(index) * 0xC2B2AE3D) % (2**63 - 1)


class EpochTaggedSampler(Sampler):
    """Yields ``(epoch, index)`` pairs of a wrapped sampler whose epoch is pinned with ``set_epoch``;
    ``skip(n)`` drops the first ``n`` indices of the next iteration (a resumed, half-done epoch). Until an
    epoch is pinned, each iteration takes the wrapped sampler's own epoch counter (which it advances)."""

    def __init__(self, sampler: Sampler) -> None:
        self.sampler = sampler
        self.epoch: int | None = None
        self._skip = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def skip(self, n: int) -> None:
        self._skip = max(0, int(n))

    def __len__(self) -> int:
        return len(self.sampler)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.epoch is None:
            epoch = int(getattr(self.sampler, "epoch", 0))
        else:
            epoch = self.epoch
            if hasattr(self.sampler, "set_epoch"):
                self.sampler.set_epoch(epoch)
        skip, self._skip = self._skip, 0
        for position, index in enumerate(iter(self.sampler)):
            if position >= skip:
                yield (epoch, index)


class SeededDataset(Dataset):
    """Loads sample ``index`` of epoch ``epoch`` (given as a pair) under its own RNG seeds; the global
    RNG state is restored afterwards, so loading has no side effect on the training RNG.

    Only the CPU generators are seeded (torch's default generator, ``random``, NumPy): samples are
    made on the CPU. ``torch.manual_seed`` would also reseed every accelerator's generator, which
    ``fork_rng(devices=[])`` does not restore (with ``num_workers=0`` on a GPU, the training's CUDA
    stream would be reset by every sample), and it queues a lazy accelerator call with a recorded
    stack trace each time (a third of a laptop batch's loading time)."""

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
            torch.default_generator.manual_seed(seed)
            random.seed(seed)
            np.random.seed(seed % (2**32))
            try:
                return self.dataset[index]
            finally:
                random.setstate(py_state)
                np.random.set_state(np_state)


class ResumableDataLoader(DataLoader):
    """A training DataLoader with epoch pinning, mid-epoch skipping and per-sample seeding (see module).

    Build it with ``ResumableDataLoader.wrap``; the constructor keeps DataLoader's signature (plus
    ``progress``) so that Lightning can re-create it with a distributed sampler. ``progress()`` returns
    ``(epoch, batches_already_done_in_epoch)``, or None without a trainer; it is read on every ``iter()``.
    """

    def __init__(self, *args: Any, progress: Progress | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.progress = progress
        self.iterated_at: tuple[int, int] | None = None  # (epoch, skipped batches) of the last iterator

    @classmethod
    def wrap(cls, dataset: Dataset, sampler: Sampler, seed: int, progress: Progress | None = None,
             **kwargs: Any) -> ResumableDataLoader:
        """``dataset`` loaded under per-sample seeds of ``seed``, in the order of ``sampler`` (epoch-tagged);
        ``kwargs``: the other DataLoader arguments (``batch_size`` required; no ``batch_sampler``)."""
        if kwargs.get("batch_size") is None or "batch_sampler" in kwargs:
            raise TypeError("ResumableDataLoader needs a batch_size and a sampler (no custom batch_sampler)")
        return cls(SeededDataset(dataset, seed), sampler=EpochTaggedSampler(sampler), progress=progress, **kwargs)

    def __iter__(self):
        tagged = _find_tagged(self)
        position = self.progress() if self.progress is not None else None
        if tagged is not None and position is not None:
            epoch, done = position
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


def _find_tagged(loader: DataLoader) -> EpochTaggedSampler | None:
    sampler = loader.sampler
    for _ in range(3):  # Lightning may wrap it (DistributedSamplerWrapper -> _DatasetSamplerWrapper)
        if isinstance(sampler, EpochTaggedSampler):
            return sampler
        sampler = getattr(sampler, "sampler", None) or getattr(getattr(sampler, "dataset", None), "_sampler", None)
    return None


def trainer_progress(trainer: Any) -> tuple[int, int]:
    """(epoch, batches done) of a Lightning Trainer: the current epoch, and when the fit loop is
    restarting from a mid-epoch checkpoint, the number of batches of that epoch already processed."""
    fit_loop = trainer.fit_loop
    epoch = int(fit_loop.epoch_progress.current.processed)
    done = 0
    if fit_loop.restarting:
        done = int(fit_loop.epoch_loop.batch_progress.current.processed)
        if fit_loop.epoch_loop.restarted_on_last or done >= (fit_loop.max_batches or 0) > 0:
            done = 0
    return epoch, done
