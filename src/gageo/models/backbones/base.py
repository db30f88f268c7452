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

Construction: every variant takes these keyword arguments (``gageo.models.build_gageo`` passes them, plus
the variant's own ``backbone_kwargs``; a config names the class as the ``backbone`` part's ``_target_``):
``encoder_dim``, ``encoder_depth``, ``encoder_heads``, ``embed_dim``, ``depth`` (blocks, two per pair-layer),
``num_heads``, ``patch_size``, ``pos_embed_grid``, ``num_object_tokens``, ``num_position_tokens``,
``supervision_layers``, ``mask_inject_mode``, ``use_global_attn_mask``, ``layerscale_init``,
``freeze_encoder``, ``activation_checkpointing`` (which blocks recompute in the backward: ``true`` / ``false``, a
list of pair-layers or ``{"every": k}``; :mod:`gageo.models.checkpointing`). ``gageo.models.backbones.get_backbone_class(name)`` finds the
class (the one ``GeoBackbone`` subclass of module ``gageo.models.backbones.<name>``, or its
``BACKBONE_CLASS``). A variant may accept extra forward keywords (WorldMirror: ``priors``); the network passes
``inputs["priors"]`` through when given.

The directional keep-mask of the global blocks (:func:`directional_keep_mask`) is shared by all variants.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from gageo.models.checkpointing import CheckpointPlan, checkpoint_plan, normalize_checkpointing
from gageo.models.layers import patch_positions

__all__ = ["GeoBackbone", "directional_keep_mask", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _recomputed(block: nn.Module):
    """``block`` called through non-reentrant activation checkpointing."""
    from torch.utils.checkpoint import checkpoint

    def run(*args, **kwargs):
        return checkpoint(block, *args, use_reentrant=False, **kwargs)

    return run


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
    * ``mask_inject_mode`` in ``MASK_INJECT_MODES``,
    * ``supervision_layers`` (sorted pair-layer indices with an intermediate projection), ``name``.
    """

    MASK_INJECT_MODES: tuple[str, ...] = ("global_kv", "global_qkv", "pre_backbone")
    # The variant's name in configs and flat settings (``backbone: pi3``); each subclass sets its own.
    name: str = ""
    # which blocks recompute in the backward pass instead of keeping their activations: the canonical form
    # of the constructor argument (a property; assigning it re-plans, as benchmarks/gpu_check.py does)
    _checkpointing: bool | list[int] | dict[str, int] = False
    checkpoint_plan: CheckpointPlan = CheckpointPlan(frozenset(), encoder=False)

    embed_dim: int
    encoder_dim: int
    patch_size: int
    num_special_tokens: int
    num_pair_layers: int
    num_task_tokens: int
    mask_inject_mode: str
    freeze_encoder: bool

    # ------------------------------------------------------------------ shared parts
    def _init_layout(self, *, depth: int, supervision_layers: Sequence[int], mask_inject_mode: str,
                     embed_dim: int, encoder_dim: int, patch_size: int, num_special_tokens: int,
                     num_object_tokens: int, num_position_tokens: int, use_global_attn_mask: bool,
                     freeze_encoder: bool, activation_checkpointing: Any = False) -> int:
        """Check the layout arguments every variant takes and set the interface attributes; returns the
        number of pair-layers."""
        if depth % 2:
            raise ValueError(f"decoder depth must be even (frame + global pairs), got {depth}")
        if mask_inject_mode not in self.MASK_INJECT_MODES:
            raise ValueError(f"mask_inject_mode must be one of {self.MASK_INJECT_MODES}, got {mask_inject_mode!r}")
        pairs = depth // 2
        for layer in supervision_layers:
            if not 0 <= layer < pairs:
                raise ValueError(f"supervision layer {layer} outside [0, {pairs - 1}] for depth {depth}")
        self.embed_dim = embed_dim
        self.encoder_dim = encoder_dim
        self.patch_size = patch_size
        self.num_special_tokens = num_special_tokens
        self.num_pair_layers = pairs
        self.num_object_tokens = num_object_tokens
        self.num_position_tokens = num_position_tokens
        self.num_task_tokens = num_object_tokens + num_position_tokens
        self.mask_inject_mode = mask_inject_mode
        self.use_global_attn_mask = use_global_attn_mask
        self.freeze_encoder = freeze_encoder
        self.activation_checkpointing = activation_checkpointing  # checked and planned by the property
        # the supervised pair-layers, each with an ``intermediate_projs`` entry (the heads' network checks
        # that it has one intermediate head pair per layer)
        self.supervision_layers: list[int] = sorted(set(int(layer) for layer in supervision_layers))
        return pairs

    @property
    def activation_checkpointing(self) -> bool | list[int] | dict[str, int]:
        """The checkpointing setting in canonical form (``True``, ``False``, sorted pair-layers, ``{"every": k}``)."""
        return self._checkpointing

    @activation_checkpointing.setter
    def activation_checkpointing(self, value: Any) -> None:
        plan = checkpoint_plan(value, self.num_pair_layers)  # refuses a bad value, naming the setting
        self._checkpointing = normalize_checkpointing(value)
        self.checkpoint_plan = plan
        encoder = getattr(self, "encoder", None)
        if encoder is not None:  # the encoder exists once the variant has built it (_init_task_parts)
            encoder.checkpoint_blocks = plan.encoder

    def _init_task_parts(self, embed_dim: int, supervision_layers: Sequence[int], freeze_encoder: bool) -> None:
        """Task tokens, the width-2C projections and the ImageNet buffers every variant has (created in
        the official order, after the decoder blocks and special tokens); freezes the encoder if asked."""
        self.learnable_queries = nn.Parameter(torch.randn(1, self.num_task_tokens, embed_dim) * 0.02)
        self.intermediate_projs = nn.ModuleDict(
            {str(layer): nn.Linear(embed_dim, 2 * embed_dim) for layer in sorted(set(supervision_layers))}
        )
        self.final_proj = nn.Linear(embed_dim, 2 * embed_dim)
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1))
        if freeze_encoder:
            self.encoder.requires_grad_(False)
        # a trainable encoder recomputes its blocks under activation_checkpointing=true; a frozen one runs
        # under no_grad (encode), where checkpointing is a no-op
        self.encoder.checkpoint_blocks = self.checkpoint_plan.encoder

    def encode(self, query_image: Tensor, reference_image: Tensor) -> dict[str, Tensor]:
        """Encoder patch tokens of both views: ``reference_tokens``, ``query_tokens`` [B,P²,C_enc]; one
        encoder pass over the reference images followed by the query images (the official frame order)."""
        if reference_image.shape != query_image.shape:
            raise ValueError(
                f"reference_image {tuple(reference_image.shape)} and query_image {tuple(query_image.shape)} differ"
            )
        b = reference_image.shape[0]
        images = torch.cat([reference_image, query_image], dim=0).to(self.image_mean.dtype)
        images = (images - self.image_mean) / self.image_std
        # bf16 weights with float32 buffers (a DeepSpeed that casts parameters only): run the encoder in
        # the weights' dtype; a no-op when buffers and weights agree
        images = images.to(self.encoder.patch_embed.proj.weight.dtype)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_encoder):
            tokens = self.encoder(images)
        return {"reference_tokens": tokens[:b], "query_tokens": tokens[b:]}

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

    # ------------------------------------------------------------------ shared decoder loop
    def block_pair(self, pair: int) -> tuple[nn.Module, nn.Module]:
        """The (frame, global) blocks of pair-layer ``pair``; each variant names them its own way."""
        raise NotImplementedError

    def decode(
        self,
        ref_view: Tensor,
        qry_view: Tensor,
        task_tokens: Tensor,
        prompt_tokens: Tensor,
        prompt_positions: Tensor,
        dense_kv: Tensor | None,
        return_layers: Sequence[int],
    ) -> dict:
        """The alternating-attention decoder shared by every variant, on per-view token sequences
        ``[special | patches]`` [B,N_special+P²,C] (reference, query). Returns the ``forward`` output dict.

        Frame blocks see ``[reference view | task tokens]`` and ``[query view | prompt tokens]`` (full
        attention, one batched call when both streams have the same length); global blocks see
        ``[reference | query | task | prompt]`` with the directional keep-mask and the dense mask-prompt
        embedding as selected by ``mask_inject_mode``. Positions, the mask and the dense K/V offsets are
        built once per forward.
        """
        b, n_view, c = ref_view.shape
        n_special = self.num_special_tokens
        n_patch = n_view - n_special
        grid = int(round(n_patch**0.5))
        n_prompt, n_task = prompt_tokens.shape[1], task_tokens.shape[1]
        device = ref_view.device
        missing = [layer for layer in return_layers if str(layer) not in self.intermediate_projs]
        if missing:
            raise ValueError(f"no intermediate projection for layers {missing}; built for {list(self.intermediate_projs)}")
        if dense_kv is not None and self.mask_inject_mode == "pre_backbone":
            qry_view = torch.cat([qry_view[:, :n_special], qry_view[:, n_special:] + dense_kv], dim=1)

        # Special and task tokens at RoPE position (0, 0), patches (row + 1, col + 1).
        zeros = torch.zeros(1, n_special, 2, dtype=torch.int64, device=device)
        view_pos = torch.cat([zeros, patch_positions(grid, grid, offset=1, device=device)[None]], dim=1)
        view_pos = view_pos.expand(b, -1, -1)
        task_pos = torch.zeros(b, n_task, 2, dtype=torch.int64, device=device)
        prompt_positions = prompt_positions.to(device=device, dtype=torch.int64)
        ref_stream_pos = torch.cat([view_pos, task_pos], dim=1)
        qry_stream_pos = torch.cat([view_pos, prompt_positions], dim=1)
        global_pos = torch.cat([view_pos, view_pos, task_pos, prompt_positions], dim=1)
        keep = None
        if n_prompt > 0 and self.use_global_attn_mask:
            keep = directional_keep_mask(n_view, n_view, n_task, n_prompt, device=device)
        dense_full = None
        if dense_kv is not None and self.mask_inject_mode in ("global_kv", "global_qkv"):
            start = n_view + n_special
            dense_full = torch.cat(
                [ref_view.new_zeros(b, start, c), dense_kv.to(ref_view.dtype),
                 ref_view.new_zeros(b, n_task + n_prompt, c)],
                dim=1,
            )
        same_length = n_task == n_prompt
        frame_pos = torch.cat([ref_stream_pos, qry_stream_pos], dim=0) if same_length else None

        tasks, prompts = task_tokens, prompt_tokens
        intermediates: dict[int, dict[str, Tensor]] = {}
        wanted = set(return_layers)
        last_frame = (ref_view, qry_view)
        recompute = self.checkpoint_plan.pairs if torch.is_grad_enabled() else frozenset()
        for pair in range(self.num_pair_layers):
            frame_block, global_block = self.block_pair(pair)
            if pair in recompute:
                frame_block, global_block = _recomputed(frame_block), _recomputed(global_block)
            ref_stream = torch.cat([ref_view, tasks], dim=1)
            qry_stream = torch.cat([qry_view, prompts], dim=1)
            if same_length:  # one batched call when both streams have the same length
                out = frame_block(torch.cat([ref_stream, qry_stream], dim=0), frame_pos)
                ref_stream, qry_stream = out[:b], out[b:]
            else:
                ref_stream = frame_block(ref_stream, ref_stream_pos)
                qry_stream = frame_block(qry_stream, qry_stream_pos)
            ref_view, tasks = ref_stream[:, :n_view], ref_stream[:, n_view:]
            qry_view, prompts = qry_stream[:, :n_view], qry_stream[:, n_view:]
            last_frame = (ref_view, qry_view)

            x = torch.cat([ref_view, qry_view, tasks, prompts], dim=1)
            if dense_full is None:
                x = global_block(x, global_pos, attn_mask=keep)
            elif self.mask_inject_mode == "global_kv":
                x = global_block(x, global_pos, attn_mask=keep, kv_input=x + dense_full)
            else:  # global_qkv: the embedding enters the tokens (and so Q and the residual) of global blocks
                x = global_block(x + dense_full, global_pos, attn_mask=keep)
            ref_view, qry_view = x[:, :n_view], x[:, n_view : 2 * n_view]
            tasks, prompts = x[:, 2 * n_view : 2 * n_view + n_task], x[:, 2 * n_view + n_task :]

            if pair in wanted:
                proj = self.intermediate_projs[str(pair)]
                ref_proj, qry_proj = proj(ref_view), proj(qry_view)
                intermediates[pair] = {
                    "task_tokens": proj(tasks),
                    "reference_patches": ref_proj[:, n_special:],
                    "query_patches": qry_proj[:, n_special:],
                    "reference_view": ref_proj,
                    "query_view": qry_proj,
                }

        features = torch.stack(
            [torch.cat([last_frame[0], ref_view], dim=-1), torch.cat([last_frame[1], qry_view], dim=-1)], dim=1
        )
        return {
            "reference_features": features[:, 0, n_special:],
            "query_features": features[:, 1, n_special:],
            "features_with_special": features,
            "task_tokens": self.final_proj(tasks),
            "intermediates": intermediates,
        }
