"""Presence diagnostics of training with target-free tiles: how well objectness tells "here" from "not here".

``PresenceDiagnostics`` collects, over one training epoch, each sample's objectness (the sigmoid of the
best object query's class logit: what ``gageo.search`` ranks windows by) with its ``has_target`` flag, and
gives the epoch's count of target-free samples, the mean objectness of positives and of negatives, and the
AUROC of objectness as a presence score (``torchmetrics``; undefined, hence absent, when the epoch had only
one kind). Values are per process (under DDP, rank 0's share is what is logged). Used by
``GAGeoLitModule`` only when the data module's ``presence`` is on or a batch holds a target-free sample
(``presence_on``); the epoch logs the summary (``presence_epoch_entries``) and one line
(``presence_epoch_line``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = ["PresenceDiagnostics", "best_query_objectness", "presence_epoch_entries", "presence_epoch_line",
           "presence_on"]


def best_query_objectness(class_logits: Tensor) -> Tensor:
    """[B,Q,1] (or [B,Q]) objectness logits -> [B] probability of the most confident query."""
    logits = class_logits.detach().float()
    if logits.dim() == 3:
        logits = logits.squeeze(-1)
    return logits.sigmoid().amax(dim=1)


class PresenceDiagnostics:
    """One epoch's objectness scores and presence labels (see the module docstring)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._scores: list[Tensor] = []
        self._labels: list[Tensor] = []

    def update(self, class_logits: Tensor, has_target: Tensor) -> None:
        self._scores.append(best_query_objectness(class_logits).cpu())
        self._labels.append(torch.as_tensor(has_target).bool().reshape(-1).cpu())

    @property
    def samples(self) -> int:
        return int(sum(label.numel() for label in self._labels))

    def summary(self) -> dict[str, float]:
        """``target_free_tiles`` (count), ``samples``, ``objectness_positive`` / ``_negative`` (means, where
        the epoch had such samples) and ``presence_auroc`` (where it had both)."""
        if not self._labels:
            return {}
        scores, labels = torch.cat(self._scores), torch.cat(self._labels)
        out = {"target_free_tiles": float((~labels).sum()), "samples": float(labels.numel())}
        if labels.any():
            out["objectness_positive"] = float(scores[labels].mean())
        if (~labels).any():
            out["objectness_negative"] = float(scores[~labels].mean())
        if labels.any() and (~labels).any():
            from torchmetrics.functional.classification import binary_auroc

            out["presence_auroc"] = float(binary_auroc(scores, labels.long()))
        return out


def presence_on(has_target: Any, presence: Any) -> bool:
    """Whether a training batch counts for the presence diagnostics: it has ``has_target`` flags and the
    data module's ``presence`` settings are on, or (no data module: ``presence`` None) it holds a
    target-free sample."""
    if has_target is None:
        return False
    if presence is not None:
        return bool(presence.on)
    return not bool(torch.as_tensor(has_target).all())


def presence_epoch_entries(summary: Mapping[str, float]) -> dict[str, float]:
    """``train/<key>`` of an epoch's ``PresenceDiagnostics.summary()`` (the sample count is only in the
    line)."""
    return {f"train/{key}": value for key, value in summary.items() if key != "samples"}


def presence_epoch_line(epoch: int, summary: Mapping[str, float]) -> str:
    """The log line of an epoch's presence summary (counts of this rank)."""
    means = ", ".join(f"{k} {v:.4f}" for k, v in summary.items() if k not in ("target_free_tiles", "samples"))
    return (f"epoch {epoch}: {int(summary['target_free_tiles'])} target-free of {int(summary['samples'])} "
            f"training samples (this rank); {means}")
