"""Gradients released as soon as the optimizer has applied them, as the official training loop does.

Lightning zeroes the gradients at the start of the next accumulation window, between that window's first
forward and its backward, so the gradients an optimizer step has just applied (4 bytes a trainable
parameter: 2.5 GB for ``large``) stay alive through the next forward, beside its activations. The official
loop frees them right after the step (``optimizer.step(); optimizer.zero_grad(set_to_none=True)``), and
``gageo.engine.memory_estimate`` counts them that way. ``ReleaseGradientsAfterStep``, a mixin of the
LightningModule, does the same: nothing reads a gradient between the step and the next window's zero_grad,
which then finds none, so every update is the one Lightning's own order gives
(``tests/test_gradient_release.py``). DeepSpeed keeps its gradients in its own partitions and clears them in
its engine's step, so there the mixin leaves the optimizer alone.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl

__all__ = ["ReleaseGradientsAfterStep"]


class ReleaseGradientsAfterStep:
    """Mixin for a ``LightningModule`` (listed before it): ``optimizer_step`` then frees every gradient."""

    def optimizer_step(self, epoch: int, batch_idx: int, optimizer: Any, optimizer_closure: Any = None) -> None:
        super().optimizer_step(epoch, batch_idx, optimizer, optimizer_closure)  # type: ignore[misc]
        if not isinstance(self.trainer.strategy, pl.strategies.DeepSpeedStrategy):  # type: ignore[attr-defined]
            optimizer.zero_grad(set_to_none=True)
