"""The interface every GAGeo backbone variant (``pi3``, ``vggt``, ``worldmirror``) implements.

A backbone owns the frozen image encoder, the alternating-attention decoder, its special tokens (registers
/ camera tokens), the task tokens (``learnable_queries``: object tokens first, then position tokens) and the
projections from width C to the head width 2C (``intermediate_projs.{l}``, ``final_proj``). The network
(:class:`gageo.models.gageo.GAGeo`) calls it in two steps so that evaluation can reuse encoder work across
prompt types:

1. ``encode(reference_image, query_image) -> {"reference_tokens", "query_tokens"}``: ImageNet normalisation
   (buffers ``image_mean`` / ``image_std``) then the encoder; [B,3,S,S] in [0,1] -> [B,P²,C_enc] each.
   Runs under ``torch.no_grad`` when the encoder is frozen.
2. ``forward(encoder_features, prompt_tokens, prompt_positions, dense_kv=None, return_layers=(),
   task_tokens=None) -> dict`` runs the decoder. Views: reference (satellite) = view 0, query = view 1.

   Inputs
     * ``encoder_features``: the dict from ``encode`` (tokens of width C_enc; a backbone whose decoder width
       C differs maps them with its own ``encoder_proj``).
     * ``prompt_tokens`` [B,K,C] (K may be 0): sparse prompt tokens, appended to the **query** stream.
     * ``prompt_positions`` [B,K,2] int64: their RoPE positions (built by the network; see its quirks).
     * ``dense_kv`` [B,P²,C] or None: dense mask-prompt embedding (row-major patches); how it enters
       depends on the backbone's ``mask_inject_mode`` (``global_kv``: added to the query patches' K/V input
       of every global block; ``global_qkv``: added to those tokens themselves in every global block;
       ``pre_backbone``: added once to the query patches before the first block).
     * ``return_layers``: pair-layer indices l (0-based; stage l is read after pair-layer l's global block)
       whose projected intermediates are returned.
     * ``task_tokens`` [B,Q,C] or None: override of the learnt task tokens (None = ``learnable_queries``),
       appended to the **reference** stream.

   Outputs
     * ``reference_features``, ``query_features`` [B,P²,2C]: concat(last frame block, last global block) of
       the patch tokens, special / task / prompt tokens removed.
     * ``features_with_special`` [B,2,N_special+P²,2C]: the same with the per-view special tokens.
     * ``task_tokens`` [B,Q,2C]: ``final_proj`` of the task-token states after the last block.
     * ``intermediates``: dict l -> {``task_tokens`` [B,Q,2C], ``reference_patches`` [B,P²,2C],
       ``query_patches`` [B,P²,2C]}, each through ``intermediate_projs[l]``; optionally also
       ``reference_view`` / ``query_view`` [B,N_special+P²,2C] (the same with the special tokens; needed
       only by the corrected camera-position option ``official_camera_positions=False``).

Construction: :class:`gageo.models.gageo.GAGeo` builds its backbone with these keyword arguments (plus
the variant's own ``backbone_kwargs``): ``encoder_dim``, ``encoder_depth``, ``encoder_heads``, ``embed_dim``,
``depth`` (blocks, two per pair-layer), ``num_heads``, ``patch_size``, ``pos_embed_grid``,
``num_object_tokens``, ``num_position_tokens``, ``supervision_layers``, ``mask_inject_mode``,
``use_global_attn_mask``, ``freeze_encoder``. ``gageo.models.backbones.get_backbone_class(name)`` finds the
class (the one ``GeoBackbone`` subclass of module ``gageo.models.backbones.<name>``, or its
``BACKBONE_CLASS``). A variant may accept extra forward keywords (WorldMirror: ``priors``); the network passes
``inputs["priors"]`` through when given.

The directional keep-mask of the global blocks (:func:`directional_keep_mask`) is shared by all variants.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["GeoBackbone", "directional_keep_mask", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def directional_keep_mask(
    n_reference: int, n_query: int, n_task: int, n_prompt: int, device: torch.device | str | None = None
) -> Tensor:
    """Boolean keep-mask [N,N] (rows = queries, cols = keys, True = may attend) of GAGeo's global blocks.

    Token order is ``[reference | query | task | prompt]``. Prompts attend only to query-view tokens and
    to themselves (diagonal); reference and task tokens never attend to prompts. Everything else is open,
    so prompt information reaches the reference view only through the query-view tokens.
    """
    n = n_reference + n_query + n_task + n_prompt
    keep = torch.ones(n, n, dtype=torch.bool, device=device)
    prompt_start = n_reference + n_query + n_task
    if n_prompt == 0:
        return keep
    keep[:, prompt_start:] = False  # nobody sees prompts ...
    keep[n_reference : n_reference + n_query, prompt_start:] = True  # ... except the query view
    keep[prompt_start:, :] = False
    keep[prompt_start:, n_reference : n_reference + n_query] = True  # prompts see the query view
    idx = torch.arange(prompt_start, n, device=device)
    keep[idx, idx] = True  # and themselves
    return keep


class GeoBackbone(nn.Module):
    """Base class of the backbone variants; see the module docstring for the forward contract.

    Subclasses set these attributes in their constructor:

    * ``embed_dim`` (C, decoder width; features and task tokens come out at 2C),
    * ``encoder_dim`` (C_enc), ``patch_size``,
    * ``num_special_tokens`` (per-view tokens in front of the patches),
    * ``num_pair_layers`` (frame + global block pairs), ``num_task_tokens`` (Q = Qb + Qh),
    * ``mask_inject_mode`` in ``MASK_INJECT_MODES``.
    """

    MASK_INJECT_MODES: tuple[str, ...] = ("global_kv", "global_qkv", "pre_backbone")

    embed_dim: int
    encoder_dim: int
    patch_size: int
    num_special_tokens: int
    num_pair_layers: int
    num_task_tokens: int
    mask_inject_mode: str
    freeze_encoder: bool

    def encode(self, reference_image: Tensor, query_image: Tensor) -> dict[str, Tensor]:
        """Encoder patch tokens of both views: ``reference_tokens``, ``query_tokens`` [B,P²,C_enc]."""
        raise NotImplementedError

    def forward(
        self,
        encoder_features: dict[str, Tensor],
        prompt_tokens: Tensor,
        prompt_positions: Tensor,
        dense_kv: Tensor | None = None,
        return_layers: Sequence[int] = (),
        task_tokens: Tensor | None = None,
    ) -> dict:
        raise NotImplementedError

    def grid_size(self, image_size: int) -> int:
        """Patches per side P for a square image of side ``image_size``."""
        if image_size % self.patch_size != 0:
            raise ValueError(f"image size {image_size} is not a multiple of the patch size {self.patch_size}")
        return image_size // self.patch_size
