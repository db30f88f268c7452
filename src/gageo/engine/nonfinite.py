"""The non-finite guard of the training loop: a step whose inputs, loss or gradients are not finite is skipped,
and too many in a row stop the run naming the batches' sample ids.

``NonFiniteGuard`` holds the counters (saved in checkpoints by the LitModule); ``gradients_finite`` is the
one-sync gradient check it uses.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from gageo.utils.logging import get_logger

__all__ = ["NonFiniteError", "NonFiniteGuard", "gradients_finite", "non_finite_inputs"]

log = get_logger(__name__)


class NonFiniteError(RuntimeError):
    """Raised when too many consecutive training steps had a non-finite loss or gradient."""


def gradients_finite(params: Sequence[Tensor]) -> bool:
    """Whether every gradient of ``params`` (``None`` skipped) is finite, in a few large ops and one host
    sync: a NaN or an infinity anywhere makes the sum of all gradient entries non-finite, so a finite sum
    answers True at once; only a non-finite sum (a non-finite entry, or finite entries whose sum overflows)
    is checked entry by entry, so the answer is exactly the per-tensor ``isfinite`` check's."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return True
    dense = [g.reshape(-1) for g in grads if not g.is_sparse]
    if len(dense) == len(grads) and bool(torch.cat(dense).sum().isfinite()):
        return True
    return all(bool(torch.isfinite(g.coalesce().values() if g.is_sparse else g).all()) for g in grads)


def drop_nonfinite_gradients(optimizer: torch.optim.Optimizer) -> bool:
    """True (and every gradient dropped, so AdamW skips every parameter: the step is a no-op) when any
    gradient of ``optimizer``'s parameters is not finite; False otherwise."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if gradients_finite(params):
        return False
    for p in params:
        p.grad = None
    return True


# the supervision targets that a target-free training window marks as NaN (gageo.data.presence)
_TARGET_KEYS = ("target_box", "target_mask", "camera_position", "rotation")


def non_finite_inputs(batch: Mapping[str, Any]) -> list[str]:
    """Names of the batch's floating tensors that hold a NaN or an infinity (e.g. a corrupt image).

    The targets of a target-free sample (``has_target`` False) are NaN by design, a mark that nothing may
    read them: those rows are not checked."""
    flags = batch.get("has_target")
    keep = None if flags is None else torch.as_tensor(flags).bool().reshape(-1)
    bad = []
    for key, value in batch.items():
        if not (isinstance(value, Tensor) and value.is_floating_point()):
            continue
        if keep is not None and key in _TARGET_KEYS and value.dim() > 0 and value.shape[0] == keep.shape[0]:
            value = value[keep.to(value.device)]
        if not torch.isfinite(value).all():
            bad.append(key)
    return bad


class NonFiniteGuard:
    """Counts skipped steps; ``limit`` consecutive ones raise :class:`NonFiniteError`."""

    def __init__(self, limit: int = 5) -> None:
        self.limit = int(limit)
        self.total = 0
        self.consecutive = 0
        self._ids: list = []

    def record(self, what: str, value: float, step: int, batch_ids: Sequence) -> None:
        """One skipped step at global ``step`` because of a non-finite ``what``."""
        self.total += 1
        self.consecutive += 1
        self._ids.extend(batch_ids)
        log.warning(f"non-finite {what} ({value}) at global step {step}; step skipped "
                    f"(sample ids {list(batch_ids)}); {self.consecutive} in a row, {self.total} in total")
        if self.consecutive >= self.limit:
            raise NonFiniteError(
                f"{self.consecutive} consecutive training steps had a non-finite {what} "
                f"(limit model.max_consecutive_nonfinite={self.limit}); stopping. "
                f"Sample ids of those batches: {self._ids}"
            )

    def finite_step(self) -> None:
        """A step that trained: the run of skipped steps is over."""
        self.consecutive = 0
        self._ids = []

    def state_dict(self) -> dict[str, int]:
        return {"total": self.total, "consecutive": self.consecutive}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.total = int(state.get("total", 0))
        self.consecutive = int(state.get("consecutive", 0))
