"""The paper's optimiser and learning-rate schedule: AdamW over the network's three LR groups, then a
per-step linear warm-up and cosine decay.

The schedule length follows the official quirk by default (``official_length``): floor(batches per epoch
/ accumulation) x epochs optimizer steps, as the official ``steps_per_epoch = len(loader) //
accumulation``, with the cosine going on past that length; otherwise the true number of optimizer steps
(Lightning's ``estimated_stepping_batches``), clamped at 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

__all__ = ["LR_GROUPS", "WarmupCosine", "build_adamw", "schedule_steps"]

LR_GROUPS: tuple[str, ...] = ("backbone", "new_tokens", "heads")


class WarmupCosine:
    """LR multiplier: linear warm-up over ``warmup_steps`` then cosine to 0 at ``total_steps``.

    Same formula as the official recipe (HF ``get_scheduler("cosine")``). A plain object (not a lambda)
    so that ``LambdaLR.state_dict`` stores it and a resumed run continues on the same curve. Past
    ``total_steps`` the multiplier stays 0 with ``clamp``; without it the cosine goes on (HF's formula,
    which rises again: what the official run does in the steps its floor-based schedule length misses).
    """

    def __init__(self, warmup_steps: int, total_steps: int, clamp: bool = True) -> None:
        self.warmup_steps = int(warmup_steps)
        self.total_steps = int(total_steps)
        self.clamp = bool(clamp)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return float(step) / float(max(1, self.warmup_steps))
        progress = (step - self.warmup_steps) / float(max(1, self.total_steps - self.warmup_steps))
        if self.clamp:
            progress = min(1.0, progress)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))


def build_adamw(net: nn.Module, cfg: Mapping[str, Any]) -> torch.optim.AdamW:
    """AdamW over ``net.param_groups()`` with ``cfg``'s ``lr_backbone`` / ``lr_new_tokens`` / ``lr_heads``,
    ``weight_decay``, ``betas`` and opt-in ``fused``."""
    groups = net.param_groups()
    unknown = set(groups) - set(LR_GROUPS)
    if unknown:
        raise ValueError(f"net.param_groups() returned unknown groups {sorted(unknown)}; expected {LR_GROUPS}")
    param_groups = []
    for name in LR_GROUPS:
        params = [p for p in groups.get(name, []) if p.requires_grad]
        if params:
            param_groups.append({"params": params, "lr": float(cfg.get(f"lr_{name}", 1e-4)), "name": name})
    if not param_groups:
        raise ValueError("the network has no trainable parameters (net.param_groups() is empty)")
    # opt-in ``fused: true``: torch's fused AdamW kernel (one pass over all parameters, ~7x faster on the
    # tiny preset's 377 small tensors on a CPU; the same update to float rounding). Default: torch's
    # per-tensor loop (on a CPU ``foreach`` is slower still: torch has no CPU foreach kernels).
    fused = bool(cfg.get("fused", False))
    return torch.optim.AdamW(
        param_groups,
        lr=param_groups[0]["lr"],
        weight_decay=float(cfg.get("weight_decay", 1e-4)),
        betas=tuple(cfg.get("betas", (0.9, 0.999))),
        **({"fused": True} if fused else {}),
    )


def schedule_steps(trainer: Any, warmup_epochs: float, official_length: bool = True) -> tuple[int, int, bool]:
    """(warm-up steps, schedule length, clamp) of the LR schedule for this trainer."""
    estimated = max(1, int(trainer.estimated_stepping_batches))  # also sets up the train dataloader
    by_epochs = trainer.max_epochs is not None and trainer.max_epochs > 0 and trainer.max_steps in (None, -1)
    max_epochs = trainer.max_epochs if by_epochs else 1
    warmup_epochs = float(warmup_epochs)
    batches = trainer.num_training_batches
    if official_length and by_epochs and math.isfinite(batches):
        steps_per_epoch = max(1, int(batches) // max(1, int(trainer.accumulate_grad_batches)))
        total_steps = steps_per_epoch * max_epochs
        warmup_steps = round(steps_per_epoch * warmup_epochs)
        return max(0, min(total_steps - 1, warmup_steps)), total_steps, False
    total_steps = estimated
    warmup_steps = min(total_steps - 1, round(total_steps * warmup_epochs / max_epochs)) if warmup_epochs else 0
    return max(0, warmup_steps), total_steps, True
