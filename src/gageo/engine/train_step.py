"""A training step's bookkeeping around its forward and loss: its random seed, prompt type and logged terms.

Every step seeds torch, ``random`` and numpy from (seed, rank, global step, micro-batch), so a run resumed
from any checkpoint draws the same numbers (dropout) as an uninterrupted one, and draws its prompt type from
(seed, optimizer step, micro-batch within the accumulation), the same on every rank (the official seeded
draw). It logs every loss term (``loss_*``) and deep-supervision term (``inter_<layer>_loss_*``) as epoch
means over the batch, and the criterion's metric entries (``TRAIN_METRIC_ENTRIES``) as means over the
samples that show their target (a target-free tile has no box to score; its objectness goes to
``gageo.engine.presence``). Plain functions of the step's numbers, the criterion's outputs and the batch;
``GAGeoLitModule`` does the seeding at its hook and the logging.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gageo.data.prompts import draw_prompt_type

__all__ = ["TRAIN_METRIC_ENTRIES", "draw_step_prompt_type", "seed_step", "step_log_entries"]

# criterion metric entries worth logging during training (no gradient; official names)
TRAIN_METRIC_ENTRIES = ("bbox_iou", "mask_iou", "pos_error", "rotation_error_deg")


def seed_step(seed: int, rank: int, global_step: int, batch_idx: int) -> None:
    """Seed torch, ``random`` and numpy for one micro-batch (module docstring): no RNG state to keep."""
    step_seed = (seed * 1_000_003 + rank * 7919 + global_step * 104_729 + batch_idx) % (2**63 - 1)
    torch.manual_seed(step_seed)
    random.seed(step_seed)
    np.random.seed(step_seed % (2**32))


def draw_step_prompt_type(seed: int, global_step: int, batch_idx: int, accumulation: int) -> str:
    """The training prompt type of a micro-batch: a uniform draw from (seed, optimizer step, micro-batch
    within the accumulation), the same on every rank and on a resumed run."""
    return draw_prompt_type(seed, [f"step/{global_step}/{batch_idx % accumulation}"])


def step_log_entries(losses: Mapping[str, Any], batch: Mapping[str, Any], batch_size: int
                     ) -> list[tuple[dict[str, Tensor], int]]:
    """What a finite training step logs beside ``train/loss``, as (entries, the batch size they are epoch
    means over): ``train/<term>`` of every scalar loss and deep-supervision term over the batch, then
    ``train/<entry>`` of the criterion's metric entries (``TRAIN_METRIC_ENTRIES``) over the samples that
    show their target (at least 1; all of them without ``has_target``). Detached; empty where none."""
    scalars = {k: v.detach() for k, v in losses.items() if isinstance(v, Tensor) and v.numel() == 1}
    shown = batch_size if batch.get("has_target") is None else int(torch.as_tensor(batch["has_target"]).sum())
    return [({f"train/{k}": v for k, v in scalars.items() if k.startswith(("loss_", "inter_"))}, batch_size),
            ({f"train/{k}": v for k, v in scalars.items() if k in TRAIN_METRIC_ENTRIES}, max(shown, 1))]
