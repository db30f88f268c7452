"""VGGT backbone extended for GAGeo: VGGT's DINOv2 patch embed + 24 frame / 24 global attention blocks.

Implements :class:`gageo.models.backbones.base.GeoBackbone` (forward contract there) with VGGT's aggregator
layout (``research/backbones.md`` §2.3): separate ``frame_blocks.{l}`` and ``global_blocks.{l}`` (pair-layer
l = frame l then global l; VGGT-1B has 24 pairs, i.e. ``depth=48`` blocks), LayerNorm eps 1e-5, qk-norm,
LayerScale 0.01, RoPE 100, and per-view special tokens ``[camera | 4 registers]`` taken from
``camera_token`` (1,2,1,C) / ``register_token`` (1,2,R,C): **index 0 for the first frame, index 1 for the
others**. The reference (satellite) is view 0, i.e. VGGT's first / world frame, so unlike π³ this backbone
is not permutation-equivariant. GAGeo's extensions are the same as for π³: task tokens on the reference
stream, sparse prompt tokens on the query stream, the directional keep-mask in global blocks and the
dense mask embedding injected per ``mask_inject_mode``; outputs concat(last frame block, last global block).

Weights: ``gageo.weights.load_vggt_weights`` maps the official ``aggregator.*`` names onto these
(``aggregator.patch_embed`` -> ``encoder``, blocks and tokens 1:1; ``patch_embed.mask_token`` and VGGT's
heads are dropped, see ``VGGT_KEY_MAP`` / ``VGGT_DROPPED`` there). GAGeo-only parameters:
``learnable_queries``, ``intermediate_projs.{l}``, ``final_proj``, ``encoder_proj`` (only when the encoder
and decoder widths differ), and the constant buffers ``image_mean`` / ``image_std``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from gageo.models.backbones.base import GeoBackbone
from gageo.models.encoder import DinoV2Encoder
from gageo.models.layers import Block, RoPE2D

__all__ = ["VGGTBackbone", "BACKBONE_CLASS", "VGGT_PAIR_LAYERS"]

VGGT_PAIR_LAYERS = 24  # VGGT-1B / WorldMirror: 24 frame + 24 global blocks (build with depth=48)


class VGGTBackbone(GeoBackbone):
    """VGGT aggregator with first-frame camera / register tokens and GAGeo's task / prompt tokens.

    Constructor arguments are those of :class:`~gageo.models.backbones.pi3.Pi3Backbone` (``depth`` counts
    blocks, two per pair-layer) plus ``num_register_tokens`` (VGGT: 4, after 1 camera token) and
    ``norm_eps`` (VGGT: 1e-5 on the block LayerNorms; the q/k norms are 1e-5 in every variant).
    """

    name = "vggt"

    def __init__(
        self,
        encoder_dim: int = 1024,
        encoder_depth: int = 24,
        encoder_heads: int = 16,
        embed_dim: int = 1024,
        depth: int = 2 * VGGT_PAIR_LAYERS,
        num_heads: int = 16,
        patch_size: int = 14,
        pos_embed_grid: int = 37,
        num_register_tokens: int = 4,
        num_object_tokens: int = 1,
        num_position_tokens: int = 1,
        supervision_layers: Sequence[int] = (4, 11, 17),
        mask_inject_mode: str = "global_kv",
        use_global_attn_mask: bool = True,
        rope_base: float = 100.0,
        mlp_ratio: float = 4.0,
        layerscale_init: float = 0.01,
        norm_eps: float = 1e-5,
        freeze_encoder: bool = True,
        activation_checkpointing: bool | Sequence[int] | Mapping[str, int] = False,
    ) -> None:
        super().__init__()
        pairs = self._init_layout(
            depth=depth, supervision_layers=supervision_layers, mask_inject_mode=mask_inject_mode,
            embed_dim=embed_dim, encoder_dim=encoder_dim, patch_size=patch_size, num_special_tokens=1 + num_register_tokens,
            num_object_tokens=num_object_tokens, num_position_tokens=num_position_tokens,
            use_global_attn_mask=use_global_attn_mask, freeze_encoder=freeze_encoder,
            activation_checkpointing=activation_checkpointing,
        )
        self.num_register_tokens = num_register_tokens  # [camera | registers]; subclasses may add more

        self.encoder = DinoV2Encoder(encoder_dim, encoder_depth, encoder_heads, patch_size, pos_embed_grid)
        self.encoder_proj = nn.Linear(encoder_dim, embed_dim) if encoder_dim != embed_dim else None
        self.rope = RoPE2D(rope_base)

        def block() -> Block:
            return Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, init_values=layerscale_init, qk_norm=True,
                         norm_eps=norm_eps, rope=self.rope)

        self.frame_blocks = nn.ModuleList(block() for _ in range(pairs))
        self.global_blocks = nn.ModuleList(block() for _ in range(pairs))
        # index 0: the first frame (GAGeo's reference view); index 1: every other frame (the query view)
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-6)
        self._init_task_parts(embed_dim, supervision_layers, freeze_encoder)

    # ------------------------------------------------------------------ per-variant hooks
    def special_tokens(self, batch: int, priors: dict | None, grid: int) -> tuple[Tensor, Tensor]:
        """Per-view special tokens ``[camera | registers]`` [B,N_special,C] of the reference (first-frame
        variant) and of the query view."""
        del priors, grid
        first = torch.cat([self.camera_token[:, 0], self.register_token[:, 0]], dim=1)
        other = torch.cat([self.camera_token[:, 1], self.register_token[:, 1]], dim=1)
        return first.expand(batch, -1, -1), other.expand(batch, -1, -1)

    def patch_tokens(self, reference: Tensor, query: Tensor, priors: dict | None) -> tuple[Tensor, Tensor]:
        """Decoder-width patch tokens of both views (WorldMirror adds its depth prior here)."""
        del priors
        return reference, query

    # ------------------------------------------------------------------ decoder
    def forward(
        self,
        encoder_features: dict[str, Tensor],
        prompt_tokens: Tensor,
        prompt_positions: Tensor,
        dense_kv: Tensor | None = None,
        return_layers: Sequence[int] = (),
        task_tokens: Tensor | None = None,
        priors: dict | None = None,
    ) -> dict:
        ref, qry = encoder_features["reference_tokens"], encoder_features["query_tokens"]
        if self.encoder_proj is not None:
            ref, qry = self.encoder_proj(ref), self.encoder_proj(qry)
        b, n_patch, _ = ref.shape
        grid = DinoV2Encoder.grid_from_tokens(n_patch)
        ref, qry = self.patch_tokens(ref, qry, priors)
        if task_tokens is None:
            task_tokens = self.learnable_queries.expand(b, -1, -1)
        ref_special, qry_special = self.special_tokens(b, priors, grid)
        ref_view = torch.cat([ref_special.to(ref.dtype), ref], dim=1)
        qry_view = torch.cat([qry_special.to(ref.dtype), qry], dim=1)
        return self.decode(ref_view, qry_view, task_tokens, prompt_tokens, prompt_positions, dense_kv, return_layers)

    def block_pair(self, pair: int) -> tuple[nn.Module, nn.Module]:
        return self.frame_blocks[pair], self.global_blocks[pair]


BACKBONE_CLASS = VGGTBackbone
