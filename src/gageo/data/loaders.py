"""DataLoaders of the data module, and ``EvalLoader``: what an evaluation loader is, as plain data.

``EvalLoader`` names one validation / test loader (``name`` ``<split>/<setup>``, e.g. ``seen/d2s``, its
split and setup, and the prompt types its batches support); ``GeoLocDataModule.eval_loaders(stage)``
lists them in dataloader order. ``LoaderOptions`` are the worker settings shared by every loader;
``training_loader`` builds the training loader (the resumable one of ``gageo.data.resumable_loader`` by
default) and ``evaluation_loaders`` the evaluation ones (sharded without padding under DDP).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from gageo.data.prompts import evaluation_collate
from gageo.data.resumable_loader import Progress, ResumableDataLoader
from gageo.data.samplers import EvalShardSampler, distributed_world


@dataclass(frozen=True)
class EvalLoader:
    """One evaluation loader: ``name`` = ``<split>/<setup>`` (``seen/d2s``, ``unseen/g2d``, CVOGL
    ``test/g2s``), ``split`` the part before the last ``/`` (the loader-name prefix: ``seen``, ``unseen``,
    a CVOGL split), ``setup`` the part after it (``d2s`` | ``g2s`` | ``g2d``), ``prompt_types`` the prompt
    types its batches support (CMA-Loc: point, box, mask; triplets and CVOGL: point only)."""

    name: str
    split: str
    setup: str
    prompt_types: tuple[str, ...]

    @classmethod
    def of(cls, split: str, setup: str, prompt_types: Iterable[str]) -> EvalLoader:
        return cls(name=f"{split}/{setup}", split=split, setup=setup, prompt_types=tuple(prompt_types))


def limit_worker_threads(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: OpenCV without its thread pool inside workers.

    OpenCV's pool is not fork-safe (a forked worker can hang in ``cv2.resize`` when the parent used
    the pool; pytorch/pytorch#1355); workers are the parallelism. torch already uses 1 thread there.
    """
    import cv2

    cv2.setNumThreads(0)


@dataclass(frozen=True)
class LoaderOptions:
    """Worker settings of every loader: ``num_workers`` (persistent when > 0), ``prefetch_factor`` (when
    > 0 workers; None = DataLoader's default), ``pin_memory``, ``multiprocessing_context`` (None = the
    platform default, ``fork`` on Linux; ``spawn`` is the safest with third-party thread pools)."""

    num_workers: int = 0
    prefetch_factor: int | None = None
    pin_memory: bool = False
    multiprocessing_context: str | None = None

    def kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"num_workers": self.num_workers, "pin_memory": self.pin_memory}
        if self.num_workers > 0:
            kwargs["persistent_workers"] = True
            kwargs["worker_init_fn"] = limit_worker_threads
            if self.multiprocessing_context is not None:
                kwargs["multiprocessing_context"] = self.multiprocessing_context
            if self.prefetch_factor is not None:
                kwargs["prefetch_factor"] = int(self.prefetch_factor)
        return kwargs


def training_loader(dataset: Dataset, sampler: Sampler, batch_size: int, collate_fn: Callable, seed: int,
                    options: LoaderOptions, progress: Progress | None = None,
                    resumable: bool = True) -> DataLoader:
    """The training loader: full batches only, worker seeds from a generator seeded by ``seed``.

    ``resumable`` (default): a ``ResumableDataLoader`` (epoch pinned from ``progress``, mid-epoch skip
    after a restart, each sample loaded under its own seed of (``seed``, epoch, index)); else a plain
    DataLoader over ``sampler`` whose random crops use the workers' torch RNG.
    """
    kwargs = dict(batch_size=batch_size, drop_last=True, collate_fn=collate_fn,
                  generator=torch.Generator().manual_seed(seed), **options.kwargs())
    if resumable:
        return ResumableDataLoader.wrap(dataset, sampler, seed, progress=progress, **kwargs)
    return DataLoader(dataset, sampler=sampler, **kwargs)


def evaluation_loaders(datasets: Iterable[Dataset], batch_size: int, options: LoaderOptions) -> list[DataLoader]:
    """One loader per dataset, in order, unshuffled, last batch kept; under DDP every sample is evaluated
    once (``EvalShardSampler``: no padded repeats), so metrics equal a single process's."""
    sharded = distributed_world() > 1
    return [
        DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=EvalShardSampler(dataset) if sharded else None,
            shuffle=False,
            drop_last=False,
            collate_fn=evaluation_collate,
            **options.kwargs(),
        )
        for dataset in datasets
    ]
