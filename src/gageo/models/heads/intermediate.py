"""Deep supervision's heads: one box head and one mask head per supervised backbone pair-layer.

They read the backbone's projected intermediates (``intermediates[l]``) as the final heads read its last
layer. Built together so that their random initialisation follows the official order (every box head, then
every mask head); the network registers the two dicts under the official checkpoint names
``inter_bbox_heads.{l}`` / ``inter_mask_heads.{l}``. No layers: no deep supervision, empty dicts.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from gageo.models.heads.box import BoxHead
from gageo.models.heads.mask import MaskHead

__all__ = ["IntermediateHeads"]


class IntermediateHeads(nn.Module):
    """``box`` / ``mask``: ``nn.ModuleDict`` layer (as a string) -> :class:`BoxHead` / :class:`MaskHead` of
    width ``in_dim`` (2C, the backbone's feature width) and MLP width ``hidden_dim`` (None: ``in_dim``)."""

    def __init__(self, layers: Sequence[int], in_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        self.layers: list[int] = sorted(set(int(layer) for layer in layers))
        self.in_dim = in_dim
        self.box = nn.ModuleDict({str(layer): BoxHead(in_dim, hidden_dim) for layer in self.layers})
        self.mask = nn.ModuleDict({str(layer): MaskHead(in_dim, hidden_dim) for layer in self.layers})
