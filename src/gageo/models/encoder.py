"""DINOv2 ViT with register tokens: the image encoder of the π³ backbone (π³'s variant, no ``mask_token``).

Parameter names follow DINOv2 / π³ (``cls_token``, ``pos_embed``, ``register_tokens``, ``patch_embed.proj``,
``blocks.{i}.*``, ``norm``), so ``backbone.encoder.*`` of the official GAGeo and π³ checkpoints loads
strictly. ``pos_embed`` is stored for a ``pos_embed_grid`` x ``pos_embed_grid`` patch grid (37 for the
518-pixel DINOv2 weights) and is resized to other grids by bicubic interpolation with antialias to an
output *size* (DINOv2-reg's ``interpolate_offset=0``), exactly as DINOv2-reg does.

``forward(images [B,3,H,W] normalised) -> [B, (H/p)*(W/p), C]``: ``x_norm_patchtokens`` (final LayerNorm,
cls and register tokens dropped).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from gageo.models.layers import Block

__all__ = ["DinoV2Encoder", "PatchEmbed"]


class PatchEmbed(nn.Module):
    """Non-overlapping patch projection ``proj`` (Conv2d k = stride = patch size) -> [B, N, C]."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2Encoder(nn.Module):
    """DINOv2 ViT with ``num_register_tokens`` registers, LayerScale and LayerNorm eps 1e-6."""

    def __init__(
        self,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        patch_size: int = 14,
        pos_embed_grid: int = 37,
        num_register_tokens: int = 4,
        mlp_ratio: float = 4.0,
        init_values: float = 1.0,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_size = patch_size
        self.pos_embed_grid = pos_embed_grid
        self.num_register_tokens = num_register_tokens
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, pos_embed_grid * pos_embed_grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, init_values=init_values, norm_eps=1e-6)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        # recompute each block in the backward pass (set by the backbone from ``activation_checkpointing``;
        # only while autograd records, i.e. when the encoder trains)
        self.checkpoint_blocks = False
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DINOv2 init: truncated-normal std .02 for pos_embed / linears, normal 1e-6 for cls / registers."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)
        for module in self.blocks.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def interpolate_pos_encoding(self, grid_h: int, grid_w: int, dtype: torch.dtype) -> Tensor:
        """pos_embed [1, 1 + grid_h*grid_w, C] for a grid_h x grid_w patch grid (bicubic, antialias)."""
        stored = self.pos_embed_grid
        if grid_h == stored and grid_w == stored:
            return self.pos_embed.to(dtype)
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        patch_pos = patch_pos.reshape(1, stored, stored, -1).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos, size=(grid_h, grid_w), mode="bicubic", antialias=True)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat((cls_pos, patch_pos), dim=1).to(dtype)

    def forward(self, images: Tensor) -> Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"DinoV2Encoder expects images [B,3,H,W], got {tuple(images.shape)}")
        b, _, h, w = images.shape
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        x = self.patch_embed(images)
        x = torch.cat((self.cls_token.expand(b, -1, -1), x), dim=1)
        x = x + self.interpolate_pos_encoding(h // self.patch_size, w // self.patch_size, x.dtype)
        x = torch.cat((x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]), dim=1)
        recompute = self.checkpoint_blocks and torch.is_grad_enabled()
        for block in self.blocks:
            x = checkpoint(block, x, use_reentrant=False) if recompute else block(x)
        x = self.norm(x)
        return x[:, 1 + self.num_register_tokens :]

    @staticmethod
    def grid_from_tokens(num_tokens: int) -> int:
        side = math.isqrt(num_tokens)
        if side * side != num_tokens:
            raise ValueError(f"{num_tokens} patch tokens do not form a square grid")
        return side
