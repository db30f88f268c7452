"""Samplers of the data module: the weighted G->S / D->S training mix and the no-padding evaluation shards.

``MixedSetupSampler`` draws each epoch's training indices from per-setup pools with per-setup counts (the
mix weights), in an order that is a function of the seed and the epoch only; ``EvalShardSampler`` splits
an evaluation set across DDP ranks so that every sample is evaluated exactly once (no padded repeats).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import torch
from torch.utils.data import Dataset, Sampler
from torch.utils.data.distributed import DistributedSampler


class MixedSetupSampler(Sampler[int]):
    """Each epoch: ``counts[setup]`` indices drawn from that setup's pool, then shuffled together.

    A pool is drawn without replacement while the count fits (repeated whole permutations beyond).
    The epoch's order comes from ``seed`` and an epoch counter advanced on every ``__iter__``, in the
    main process, so it does not depend on workers; ``set_epoch`` pins the counter (resume, DDP).
    """

    def __init__(self, pools: Mapping[str, list[int]], counts: Mapping[str, int], seed: int = 0) -> None:
        self.pools = {k: list(v) for k, v in pools.items() if counts.get(k, 0) > 0 and len(v) > 0}
        self.counts = {k: int(counts[k]) for k in self.pools}
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return sum(self.counts.values())

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        self.epoch += 1
        chosen: list[int] = []
        for setup in sorted(self.pools):
            pool, count = self.pools[setup], self.counts[setup]
            picks: list[int] = []
            while len(picks) < count:
                order = torch.randperm(len(pool), generator=generator).tolist()
                picks.extend(pool[i] for i in order[: count - len(picks)])
            chosen.extend(picks)
        order = torch.randperm(len(chosen), generator=generator).tolist()
        return iter([chosen[i] for i in order])


class EvalShardSampler(DistributedSampler):
    """Evaluation sharding without padding: rank ``r`` of ``W`` gets indices ``r, r + W, r + 2W, ...``.

    Every sample is evaluated exactly once across ranks (shards differ in length by at most one), so
    metrics summed over ranks equal the single-process metrics. Lightning's default for evaluation under
    DDP pads the shards by repeating samples, which biases the metrics; being a ``DistributedSampler``
    subclass, this one is kept by Lightning instead of being replaced.
    """

    def __init__(self, dataset: Dataset, num_replicas: int | None = None, rank: int | None = None) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False, drop_last=False)
        self.indices = list(range(self.rank, len(dataset), self.num_replicas))  # type: ignore[arg-type]
        self.num_samples = len(self.indices)
        self.total_size = len(dataset)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def distributed_world() -> int:
    """Number of processes of the initialised default process group (1 without one)."""
    return torch.distributed.get_world_size() if torch.distributed.is_available() and torch.distributed.is_initialized() else 1
