"""Presence diagnostics of training with target-free tiles: how well objectness tells "here" from "not here".

``PresenceDiagnostics`` collects, over one training epoch, each sample's objectness (the sigmoid of the
best object query's class logit: what ``gageo.search`` ranks windows by) with its ``has_target`` flag, and
gives the epoch's count of target-free samples, the mean objectness of positives and of negatives, and the
AUROC of objectness as a presence score (``torchmetrics``; undefined, hence absent, when the epoch had only
one kind). Values are per process (under DDP, rank 0's share is what is logged). Used by
``GAGeoLitModule`` only when the data module's ``presence`` is on or a batch holds a target-free sample.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["PresenceDiagnostics", "best_query_objectness"]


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
