"""SAM-style mask head: hypernetwork kernels from the object tokens applied to upscaled reference features.

``forward(object_tokens [B,Qb,D], reference_features [B,P²,D], output_size S) ->
{"mask_logits" [B,Qb,S,S], "iou_pred" [B,Qb]}``. The features are upscaled 4x by ``output_upscaling``
(ConvT D->D/4 k2s2, LayerNorm2d, GELU, ConvT D/4->D/8 k2s2, GELU); ``output_hypernetwork_mlp`` (shared by
all object tokens) gives D/8 kernels; the 4P x 4P logits are resized bilinearly (align_corners=False) to S.
``iou_prediction_head`` is a sigmoid MLP D -> D/4 -> D/4 -> 1 (unused by the losses; kept for checkpoints).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from gageo.models.layers import MLP, LayerNorm2d

__all__ = ["MaskHead"]


class MaskHead(nn.Module):
    def __init__(self, in_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        hidden_dim = hidden_dim or in_dim
        self.in_dim = in_dim
        self.output_upscaling = nn.Sequential(
            nn.ConvTranspose2d(in_dim, in_dim // 4, kernel_size=2, stride=2),
            LayerNorm2d(in_dim // 4),
            nn.GELU(),
            nn.ConvTranspose2d(in_dim // 4, in_dim // 8, kernel_size=2, stride=2),
            nn.GELU(),
        )
        self.output_hypernetwork_mlp = MLP(in_dim, hidden_dim, in_dim // 8, 3)
        self.iou_prediction_head = MLP(in_dim, in_dim // 4, 1, 3, sigmoid_output=True)

    def forward(self, object_tokens: Tensor, reference_features: Tensor, output_size: int) -> dict[str, Tensor]:
        b, n, d = reference_features.shape
        grid = int(round(n**0.5))
        src = reference_features.transpose(1, 2).reshape(b, d, grid, grid)
        upscaled = self.output_upscaling(src)
        _, c, h, w = upscaled.shape
        kernels = self.output_hypernetwork_mlp(object_tokens)  # [B,Qb,D/8]
        masks = (kernels @ upscaled.reshape(b, c, h * w)).reshape(b, -1, h, w)
        if (h, w) != (output_size, output_size):
            masks = F.interpolate(masks, size=(output_size, output_size), mode="bilinear", align_corners=False)
        return {"mask_logits": masks, "iou_pred": self.iou_prediction_head(object_tokens).squeeze(-1)}
