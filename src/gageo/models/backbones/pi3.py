"""π³ backbone extended for GAGeo: DINOv2-reg encoder + alternating frame / global attention decoder.

Implements :class:`gageo.models.backbones.base.GeoBackbone` (see there for the forward contract). Token
streams per view (reference = view 0, query = view 1), with the same ``num_register_tokens`` shared
registers in front of both views (π³: no view-specific parameter, hence permutation-equivariant):

* frame blocks (even ``decoder.{2l}``): ``[reg | reference patches | task]`` and ``[reg | query patches |
  prompts]``, each plain full self-attention;
* global blocks (odd ``decoder.{2l+1}``): ``[reference(reg+patches) | query(reg+patches) | task | prompts]``
  with the directional keep-mask when prompts are present, and the dense mask embedding on the query
  patches' K/V input (``mask_inject_mode="global_kv"``).

RoPE positions: patches (row+1, col+1); registers and task tokens (0, 0); prompts as given. Names follow the
official checkpoint: ``encoder.*``, ``decoder.{i}.*``, ``register_token``, ``learnable_queries``,
``intermediate_projs.{l}``, ``final_proj``, ``image_mean``, ``image_std`` (plus ``encoder_proj`` only when the
encoder and decoder widths differ, which never happens at the official size).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from gageo.models.backbones.base import GeoBackbone
from gageo.models.encoder import DinoV2Encoder
from gageo.models.layers import Block, RoPE2D

__all__ = ["Pi3Backbone"]


class Pi3Backbone(GeoBackbone):
    """π³ encoder + decoder with GAGeo's task tokens, prompt tokens, mask injection and projections."""

    name = "pi3"

    def __init__(
        self,
        encoder_dim: int = 1024,
        encoder_depth: int = 24,
        encoder_heads: int = 16,
        embed_dim: int = 1024,
        depth: int = 36,
        num_heads: int = 16,
        patch_size: int = 14,
        pos_embed_grid: int = 37,
        num_register_tokens: int = 5,
        num_object_tokens: int = 1,
        num_position_tokens: int = 1,
        supervision_layers: Sequence[int] = (4, 11, 17),
        mask_inject_mode: str = "global_kv",
        use_global_attn_mask: bool = True,
        rope_base: float = 100.0,
        mlp_ratio: float = 4.0,
        layerscale_init: float = 0.01,
        freeze_encoder: bool = True,
        activation_checkpointing: bool | Sequence[int] | Mapping[str, int] = False,
    ) -> None:
        super().__init__()
        self._init_layout(
            depth=depth, supervision_layers=supervision_layers, mask_inject_mode=mask_inject_mode,
            embed_dim=embed_dim, encoder_dim=encoder_dim, patch_size=patch_size, num_special_tokens=num_register_tokens,
            num_object_tokens=num_object_tokens, num_position_tokens=num_position_tokens,
            use_global_attn_mask=use_global_attn_mask, freeze_encoder=freeze_encoder,
            activation_checkpointing=activation_checkpointing,
        )

        self.encoder = DinoV2Encoder(encoder_dim, encoder_depth, encoder_heads, patch_size, pos_embed_grid)
        self.encoder_proj = nn.Linear(encoder_dim, embed_dim) if encoder_dim != embed_dim else None
        self.rope = RoPE2D(rope_base)
        self.decoder = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, init_values=layerscale_init, qk_norm=True, rope=self.rope)
            for _ in range(depth)
        )
        self.register_token = nn.Parameter(torch.randn(1, 1, num_register_tokens, embed_dim) * 1e-6)
        self._init_task_parts(embed_dim, supervision_layers, freeze_encoder)

    # ------------------------------------------------------------------ decoder
    def forward(
        self,
        encoder_features: dict[str, Tensor],
        prompt_tokens: Tensor,
        prompt_positions: Tensor,
        dense_kv: Tensor | None = None,
        return_layers: Sequence[int] = (),
        task_tokens: Tensor | None = None,
    ) -> dict:
        ref, qry = encoder_features["reference_tokens"], encoder_features["query_tokens"]
        if self.encoder_proj is not None:
            ref, qry = self.encoder_proj(ref), self.encoder_proj(qry)
        b = ref.shape[0]
        if task_tokens is None:
            task_tokens = self.learnable_queries.expand(b, -1, -1)
        registers = self.register_token[0].expand(b, -1, -1)  # the same 5 registers on both views
        ref_view = torch.cat([registers, ref], dim=1)
        qry_view = torch.cat([registers, qry], dim=1)
        return self.decode(ref_view, qry_view, task_tokens, prompt_tokens, prompt_positions, dense_kv, return_layers)

    def block_pair(self, pair: int) -> tuple[nn.Module, nn.Module]:
        return self.decoder[2 * pair], self.decoder[2 * pair + 1]
