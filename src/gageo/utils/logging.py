"""Rank-aware logging: a ``logging.Logger`` adapter that prefixes the process rank and, by default,
prints only on rank 0, so DDP runs do not repeat every message once per process."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from lightning.pytorch.utilities.rank_zero import rank_zero_only


class RankedLogger(logging.LoggerAdapter):
    """Logger that logs on rank 0 only (``rank_zero_only=True``) or on every rank with a prefix."""

    def __init__(self, name: str = __name__, rank_zero_only: bool = True,
                 extra: Mapping[str, object] | None = None) -> None:
        super().__init__(logger=logging.getLogger(name), extra=extra)
        self.rank_zero_only = rank_zero_only

    def log(self, level: int, msg: str, *args: Any, **kwargs: Any) -> None:
        if not self.isEnabledFor(level):
            return
        rank = getattr(rank_zero_only, "rank", 0) or 0
        msg, kwargs = self.process(msg, kwargs)
        if self.rank_zero_only and rank != 0:
            return
        prefix = f"[rank: {rank}] " if rank else ""
        self.logger.log(level, prefix + msg, *args, **kwargs)


def get_logger(name: str, rank_zero_only: bool = True) -> RankedLogger:
    return RankedLogger(name, rank_zero_only=rank_zero_only)
