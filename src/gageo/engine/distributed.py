"""Decisions every rank must take together: whether an evaluation metric saw any sample on any rank.

``compute()`` of a torchmetrics metric synchronises across ranks, so all ranks must agree on which metrics
to compute even when uneven evaluation shards leave one rank without a batch of some loader.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

__all__ = ["updated_on_any_rank"]


def _update_count(metric: Any) -> int:
    """How many updates a torchmetrics Metric saw in this process (1 for objects that do not count)."""
    count = getattr(metric, "_update_count", None)
    return int(count) if count is not None else 1


def updated_on_any_rank(metrics: Sequence[Any], strategy: Any | None, device: torch.device) -> list[bool]:
    """Whether each metric saw an update on any rank: one all-reduce (through ``strategy``; None = one
    process) of the per-process update counts."""
    counts = torch.tensor([_update_count(m) for m in metrics], dtype=torch.int64, device=device)
    if strategy is not None and len(metrics) > 0:
        counts = strategy.reduce(counts, reduce_op="sum")
    return [bool(c > 0) for c in counts.tolist()]
