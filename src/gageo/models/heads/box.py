"""Box head: DETR-style MLP on the object task tokens -> normalised cxcywh boxes + objectness logits.

``forward(object_tokens [B,Qb,D]) -> {"pred_boxes" [B,Qb,4] sigmoid cxcywh in [0,1] of the reference image,
"class_logits" [B,Qb,1], "bbox_scores" [B,Qb]}``. Names: ``bbox_embed.layers.{0,1,2}``, ``class_embed``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from gageo.models.layers import MLP

__all__ = ["BoxHead"]


class BoxHead(nn.Module):
    def __init__(self, in_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        hidden_dim = hidden_dim or in_dim
        self.bbox_embed = MLP(in_dim, hidden_dim, 4, 3)
        self.class_embed = nn.Linear(in_dim, 1)

    def forward(self, object_tokens: Tensor) -> dict[str, Tensor]:
        # the sigmoid in float32: under bf16 autocast a bf16 box would sit on 2^-9 steps (1-2 px at 518)
        boxes = torch.sigmoid(self.bbox_embed(object_tokens).float())
        logits = self.class_embed(object_tokens)
        return {"pred_boxes": boxes, "class_logits": logits, "bbox_scores": torch.sigmoid(logits).squeeze(-1)}
