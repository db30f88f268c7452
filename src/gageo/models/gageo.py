"""The GAGeo network: frozen image encoder + SAM2-style prompt encoder + alternating-attention backbone + heads.

One forward localises the prompted query-view object in the reference (satellite) image (box + mask) and
predicts the query camera's position (pixel heatmap, soft-argmax) and rotation relative to the reference.
State-dict names mirror the official ``CrossViewLocalizer`` checkpoint (manifest
``reference/gageo_state_dict.tsv``) without its ``backbone.masked_blocks.*`` aliases: ``backbone.*``,
``prompt_encoder.*``, ``bbox_head``, ``mask_head``, ``heatmap_head``, ``camera_head``, ``contrastive_head``,
``inter_bbox_heads.{l}``, ``inter_mask_heads.{l}``.

Official quirks: each is one constructor option whose default reproduces the official checkpoint's behaviour
and whose alternative is the corrected one (the single place they are documented is ``QUIRKS`` below).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from gageo.models.backbones import get_backbone_class
from gageo.models.backbones.base import GeoBackbone
from gageo.models.heads import BoxHead, ContrastiveHead, HeatmapHead, MaskHead, Pi3CameraHead
from gageo.models.io import PROMPT_TYPES, AuxOutputs, NetInputs, NetOutputs, canonical_prompt_type
from gageo.models.presets import preset_kwargs
from gageo.models.prompt_encoder import PromptEncoder

__all__ = ["GAGeo", "QUIRKS", "build_gageo", "prompt_coords", "prompt_rope_positions"]


QUIRKS: dict[str, str] = {
    "official_prompt_rope": (
        "True (official): a prompt token's RoPE position is int64(fp32(x/S)*P), int64(fp32(y/S)*P) put into the "
        "(row, col) slots in that order (x into the row slot), truncated, without the +1 that patches get; a box's "
        "second corner is x/S + w/S; the point's padding token gets (0, 0). False (corrected): (row, col) = "
        "(floor(y/S*P)+1, floor(x/S*P)+1) clamped to the patch grid [1, P], with corners (x+w)/S, i.e. the "
        "position of the patch under the prompt."
    ),
    "official_camera_positions": (
        "True (official): the camera decoder runs on the P² patch features only, with RoPE positions (row, col) "
        "without +1. False (corrected): π³'s own layout, as in its pretraining: the register tokens at (0, 0) "
        "go through the decoder too and patches get (row+1, col+1). (RoPE is relative, so the missing +1 alone "
        "only changes rounding; the missing registers change the result.)"
    ),
    "official_mask_resize": (
        "True (official): the mask prompt is resized bilinearly to 4P x 4P with antialias=False. "
        "False (corrected): antialias=True, as SAM2 itself does."
    ),
    "official_contrastive_eval_update": (
        "True (official): every forward that receives both contrastive masks updates the MoCo state (EMA of "
        "encoder_k, FIFO queue), in eval mode too. False (corrected): in eval mode the loss is computed without "
        "touching the state."
    ),
}

# Parameter-name fragments of GAGeo's newly introduced tokens / projections: the ``new_tokens`` LR group.
# New (non-pretrained-decoder) tokens and projections get the "new tokens" learning rate. VGGT's camera
# token and WorldMirror's prior embedders are tokens in the same sense as pi3's register token.
_NEW_TOKEN_KEYS = ("learnable_queries", "register_token", "camera_token", "intermediate_projs", "encoder_proj",
                   "prompt_proj", "sparse_proj", "dense_proj", "pose_embed", "intrinsics_embed", "depth_embed")

# Floating inputs cast to the weights' dtype at the top of ``forward`` (besides ``encoder_features``).
_FLOAT_INPUTS = ("query_image", "reference_image", "prompt_point", "prompt_box", "prompt_mask",
                 "contrastive_query_mask", "contrastive_reference_mask")


def prompt_coords(kind: str, prompt: Tensor, image_size: int, official: bool = True) -> Tensor:
    """Normalised (x, y) [B,2,2] of the two sparse prompt tokens, in float32.

    ``kind`` ``point``: ``prompt`` [B,2] px, the second token is SAM's padding token at (0, 0); ``box``:
    [B,4] px xywh, the two corners. Official: corner 2 = x/S + w/S (a sum of normalised values);
    corrected (``official=False``): (x + w)/S.
    """
    s = float(image_size)
    prompt = prompt.float()
    if kind == "point":
        first = prompt / s
        return torch.stack([first, torch.zeros_like(first)], dim=1)
    if kind != "box":
        raise ValueError(f"prompt kind must be 'point' or 'box', got {kind!r}")
    x, y, w, h = (prompt[:, i] / s for i in range(4))
    if official:
        second = torch.stack([x + w, y + h], dim=-1)
    else:
        second = torch.stack([(prompt[:, 0] + prompt[:, 2]) / s, (prompt[:, 1] + prompt[:, 3]) / s], dim=-1)
    return torch.stack([torch.stack([x, y], dim=-1), second], dim=1)


def prompt_rope_positions(kind: str, prompt: Tensor, image_size: int, grid: int, official: bool = True) -> Tensor:
    """RoPE positions [B,2,2] int64 of the sparse prompt tokens (``QUIRKS['official_prompt_rope']``).

    Official: int64(fp32(coord * P)) with x into slot 0 and y into slot 1 (truncation, no +1). Corrected:
    (row, col) = (floor(y*P)+1, floor(x*P)+1) clamped to [1, P]; the point's padding token stays at (0, 0).
    """
    coords = prompt_coords(kind, prompt, image_size, official=official)
    if official:
        return (coords * grid).to(torch.int64)
    rows = torch.floor(coords[..., 1] * grid).to(torch.int64).clamp(0, grid - 1) + 1
    cols = torch.floor(coords[..., 0] * grid).to(torch.int64).clamp(0, grid - 1) + 1
    pos = torch.stack([rows, cols], dim=-1)
    if kind == "point":
        pos[:, 1] = 0
    return pos



def _checkable(t: Tensor) -> bool:
    """Whether a value check may look at ``t`` (not a meta tensor, not while ``torch.export`` / ``torch.compile``
    traces the forward, where a data-dependent branch cannot be expressed)."""
    return not t.is_meta and not torch.compiler.is_compiling()

class GAGeo(nn.Module):
    """GAGeo network (pure ``nn.Module``; knows nothing of configs).

    Constructor (plain arguments; ``gageo.models.build_gageo`` fills them from a size preset):
    ``backbone`` (``pi3`` | ``vggt`` | ``worldmirror``), ``image_size`` S (multiple of ``patch_size``),
    encoder ``encoder_dim`` / ``encoder_depth`` / ``encoder_heads`` / ``pos_embed_grid``, decoder ``embed_dim``
    C / ``depth`` (blocks, 2 per pair-layer) / ``num_heads``, ``head_dim`` (hidden width of box / mask MLPs,
    default 2C), task tokens ``num_object_tokens`` Qb / ``num_position_tokens`` Qh, deep supervision
    ``supervision_layers`` (pair-layer indices; empty = no deep supervision, no intermediate heads), camera head
    ``camera_out_dim`` / ``camera_depth`` / ``camera_heads`` (default C // 64), prompt encoder
    ``sam_embed_dim`` / ``mask_in_chans``, ``mask_inject_mode`` (``global_kv`` | ``global_qkv`` |
    ``pre_backbone``), ``use_global_attn_mask``, MoCo ``contrastive`` / ``contrastive_proj_dim`` /
    ``contrastive_queue_size`` / ``contrastive_momentum`` / ``contrastive_temperature`` /
    ``contrastive_all_gather`` / ``contrastive_key_encoder_ema`` (``official`` | ``fp32_master``, see
    ``docs/moco_ema.md``), freezing ``freeze_encoder`` / ``freeze_prompt_encoder`` (SAM parts; default
    = ``freeze_encoder``), the quirk flags of ``QUIRKS``, ``activation_checkpointing`` (recompute decoder
    blocks in the backward pass: paper-scale training memory for compute), and ``backbone_kwargs`` (extra
    variant arguments).

    ``forward(inputs: NetInputs, return_aux=None) -> NetOutputs``: the fields, shapes and conventions are
    documented once, in ``gageo.models.io``. With both contrastive masks and a contrastive head,
    ``contrastive_loss`` is computed and the MoCo state updated; ``aux_outputs`` (one ``AuxOutputs`` per
    supervised layer) comes when ``return_aux`` (default: ``self.training``).

    Weight dtype: the network also runs with its weights cast to bf16 (DeepSpeed's bf16 mode, the official
    multi-GPU recipe; no autocast). As the official forward does, every floating input (images, prompts,
    masks, contrastive masks, cached encoder features) is cast to the weights' dtype (:attr:`weight_dtype`)
    first, so fp32 inputs work; internal tensors follow the dtype of what they meet. Outputs are then in the
    weights' dtype except where the computation is float32 on purpose: ``pred_boxes`` (sigmoid in float32),
    ``position`` (bf16 probabilities times a float32 soft-argmax axis, as the official head) and
    ``rotation_matrix`` / Euler angles (SVD in float32). With float32 weights nothing is cast.
    """

    def __init__(
        self,
        backbone: str = "pi3",
        image_size: int = 518,
        patch_size: int = 14,
        encoder_dim: int = 1024,
        encoder_depth: int = 24,
        encoder_heads: int = 16,
        pos_embed_grid: int = 37,
        embed_dim: int = 1024,
        depth: int = 36,
        num_heads: int = 16,
        head_dim: int | None = None,
        num_object_tokens: int = 1,
        num_position_tokens: int = 1,
        supervision_layers: Sequence[int] = (4, 11, 17),
        camera_out_dim: int = 512,
        camera_depth: int = 5,
        camera_heads: int | None = None,
        sam_embed_dim: int | None = 256,
        mask_in_chans: int = 16,
        mask_inject_mode: str = "global_kv",
        use_global_attn_mask: bool = True,
        contrastive: bool = True,
        contrastive_proj_dim: int = 256,
        contrastive_queue_size: int = 16384,
        contrastive_momentum: float = 0.999,
        contrastive_temperature: float = 0.07,
        contrastive_all_gather: bool = False,
        contrastive_key_encoder_ema: str = "official",
        freeze_encoder: bool = True,
        freeze_prompt_encoder: bool | None = None,
        official_prompt_rope: bool = True,
        official_camera_positions: bool = True,
        official_mask_resize: bool = True,
        official_contrastive_eval_update: bool = True,
        activation_checkpointing: bool = False,
        decoder_layerscale_init: float = 0.01,
        backbone_kwargs: dict | None = None,
    ) -> None:
        arguments = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        super().__init__()
        # the constructor arguments, JSON-ready: what save_pretrained writes and GAGeo(**init_kwargs) rebuilds
        self.init_kwargs: dict[str, Any] = {k: list(v) if isinstance(v, tuple) else v for k, v in arguments.items()}
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} must be a multiple of patch_size {patch_size}")
        if num_object_tokens < 1 or num_position_tokens < 1:
            raise ValueError("num_object_tokens and num_position_tokens must be >= 1")
        layers = sorted(set(int(x) for x in supervision_layers))
        self.image_size = image_size
        self.patch_size = patch_size
        self.grid = image_size // patch_size
        self.embed_dim = embed_dim
        self.num_object_tokens = num_object_tokens
        self.num_position_tokens = num_position_tokens
        self.supervision_layers: list[int] = layers
        self.official_prompt_rope = official_prompt_rope
        self.official_camera_positions = official_camera_positions
        self.official_contrastive_eval_update = official_contrastive_eval_update
        self.backbone_name = backbone
        feature_dim = 2 * embed_dim
        head_dim = head_dim or feature_dim

        backbone_cls = get_backbone_class(backbone)
        self.backbone: GeoBackbone = backbone_cls(
            encoder_dim=encoder_dim, encoder_depth=encoder_depth, encoder_heads=encoder_heads,
            embed_dim=embed_dim, depth=depth, num_heads=num_heads, patch_size=patch_size,
            pos_embed_grid=pos_embed_grid, num_object_tokens=num_object_tokens,
            num_position_tokens=num_position_tokens, supervision_layers=layers,
            mask_inject_mode=mask_inject_mode, use_global_attn_mask=use_global_attn_mask,
            freeze_encoder=freeze_encoder, layerscale_init=decoder_layerscale_init, **(backbone_kwargs or {}),
        )
        self.backbone.activation_checkpointing = activation_checkpointing
        self.prompt_encoder = PromptEncoder(
            embed_dim, (self.grid, self.grid), (image_size, image_size), mask_in_chans=mask_in_chans,
            sam_embed_dim=sam_embed_dim, mask_resize_antialias=not official_mask_resize,
        )
        self.freeze_prompt_encoder = freeze_encoder if freeze_prompt_encoder is None else freeze_prompt_encoder
        if self.freeze_prompt_encoder:
            for name in PromptEncoder.SAM_PARTS:
                getattr(self.prompt_encoder, name).requires_grad_(False)

        self.bbox_head = BoxHead(feature_dim, head_dim)
        self.mask_head = MaskHead(feature_dim, head_dim)
        self.heatmap_head = HeatmapHead(feature_dim)
        self.camera_head = Pi3CameraHead(
            feature_dim, embed_dim, camera_heads or max(1, embed_dim // 64), camera_out_dim, camera_depth,
            position_offset=0 if official_camera_positions else 1,
        )
        self.contrastive_head = (
            ContrastiveHead(feature_dim, contrastive_proj_dim, contrastive_queue_size, contrastive_momentum,
                            contrastive_temperature, contrastive_all_gather, contrastive_key_encoder_ema)
            if contrastive else None
        )
        self.inter_bbox_heads = nn.ModuleDict({str(layer): BoxHead(feature_dim, head_dim) for layer in layers})
        self.inter_mask_heads = nn.ModuleDict({str(layer): MaskHead(feature_dim, head_dim) for layer in layers})

    # ------------------------------------------------------------------ helpers
    @property
    def weight_dtype(self) -> torch.dtype:
        """dtype of the network's weights (float32; bf16 once cast, e.g. by DeepSpeed's bf16 mode)."""
        return self.backbone.final_proj.weight.dtype

    def _to_weight_dtype(self, value: Any) -> Any:
        dtype = self.weight_dtype
        if isinstance(value, Tensor) and value.is_floating_point() and value.dtype != dtype:
            return value.to(dtype)
        return value

    def cast_inputs(self, inputs: NetInputs) -> NetInputs:
        """A copy of ``inputs`` with every floating input tensor (and the cached encoder features) in
        :attr:`weight_dtype`; the official forward does the same with its ``image_mean`` dtype."""
        out: NetInputs = dict(inputs)  # type: ignore[assignment]
        for key in _FLOAT_INPUTS:
            if key in out:
                out[key] = self._to_weight_dtype(out[key])
        if isinstance(out.get("encoder_features"), dict):
            out["encoder_features"] = {k: self._to_weight_dtype(v) for k, v in out["encoder_features"].items()}
        return out

    def encode(self, query_image: Tensor, reference_image: Tensor) -> dict[str, Tensor]:
        """Encoder patch tokens of both views (no autograd when the encoder is frozen); reusable as
        ``inputs["encoder_features"]`` across prompt types on the same pairs."""
        self._check_image(query_image, "query_image")
        self._check_image(reference_image, "reference_image")
        return self.backbone.encode(self._to_weight_dtype(query_image), self._to_weight_dtype(reference_image))

    def _check_image(self, image: Tensor, name: str) -> None:
        if not isinstance(image, Tensor) or image.ndim != 4 or image.shape[1] != 3:
            shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
            raise ValueError(f"GAGeo input {name!r} must be [B,3,S,S], got {shape}")
        if image.shape[-1] != self.image_size or image.shape[-2] != self.image_size:
            raise ValueError(
                f"GAGeo input {name!r} is {image.shape[-2]}x{image.shape[-1]} but the model was built for "
                f"image_size {self.image_size}"
            )

    def _require(self, inputs: dict, key: str, shape_tail: tuple[int, ...]) -> Tensor:
        if key not in inputs or inputs[key] is None:
            raise KeyError(f"GAGeo inputs lack {key!r}, required by prompt_type {inputs.get('prompt_type')!r}")
        value = inputs[key]
        if not isinstance(value, Tensor) or value.ndim != 1 + len(shape_tail) or tuple(value.shape[1:]) != shape_tail:
            shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(f"GAGeo input {key!r} must be [B,{','.join(map(str, shape_tail))}], got {shape}")
        return value

    def prompt_rope_positions(self, kind: str, prompt: Tensor) -> Tensor:
        """RoPE positions [B,2,2] int64 of the two sparse prompt tokens; see :func:`prompt_rope_positions`."""
        return prompt_rope_positions(kind, prompt, self.image_size, self.grid, official=self.official_prompt_rope)

    def encode_prompt(self, inputs: NetInputs) -> tuple[Tensor, Tensor, Tensor | None]:
        raw = inputs.get("prompt_type")
        kind = canonical_prompt_type(raw)
        if kind is None:
            raise ValueError(f"GAGeo inputs 'prompt_type' must be one of {PROMPT_TYPES}, got {raw!r}")
        if kind == "point":
            point = self._require(inputs, "prompt_point", (2,)).float()
            if _checkable(point) and (point < 0).any():
                raise ValueError("GAGeo input 'prompt_point' has negative pixel coordinates")
            labels = torch.ones(point.shape[0], 1, device=point.device)
            sparse, _ = self.prompt_encoder(points=(point[:, None], labels))
            return sparse, self.prompt_rope_positions("point", point), None
        if kind == "box":
            box = self._require(inputs, "prompt_box", (4,)).float()
            if _checkable(box) and (box < 0).any():
                raise ValueError("GAGeo input 'prompt_box' has negative values (expects pixel x, y, w, h)")
            sparse, _ = self.prompt_encoder(boxes=box[:, None])
            return sparse, self.prompt_rope_positions("box", box), None
        mask = inputs.get("prompt_mask")
        if not isinstance(mask, Tensor) or mask.ndim != 4 or mask.shape[1] != 1:
            shape = tuple(mask.shape) if isinstance(mask, Tensor) else mask
            raise ValueError(f"GAGeo input 'prompt_mask' must be [B,1,H,W] for prompt_type 'mask', got {shape}")
        sparse, dense = self.prompt_encoder(masks=mask)
        positions = torch.zeros(mask.shape[0], 0, 2, dtype=torch.int64, device=mask.device)
        return sparse, positions, dense.flatten(2).transpose(1, 2)

    def _position_and_camera(self, task: Tensor, reference: Tensor, query: Tensor,
                             views: tuple[Tensor, Tensor] | None = None) -> dict[str, Tensor]:
        out = self.heatmap_head(task[:, self.num_object_tokens :], reference, self.image_size)
        if self.official_camera_positions:
            out.update(self.camera_head(reference, query))
        else:
            if views is None:
                raise ValueError(f"official_camera_positions=False needs the backbone's special tokens; "
                                 f"backbone {self.backbone_name!r} does not return them")
            out.update(self.camera_head(views[0], views[1], num_special=self.backbone.num_special_tokens))
        return out

    def _box_and_mask(self, box_head: BoxHead, mask_head: MaskHead, task: Tensor, reference: Tensor) -> dict:
        objects = task[:, : self.num_object_tokens]
        out = box_head(objects)
        out.update(mask_head(objects, reference, self.image_size))
        return out

    # ------------------------------------------------------------------ forward
    def forward(self, inputs: NetInputs, return_aux: bool | None = None) -> NetOutputs:
        return_aux = self.training if return_aux is None else return_aux
        inputs = self.cast_inputs(inputs)
        features = inputs.get("encoder_features")
        if features is None:
            features = self.encode(inputs["query_image"], inputs["reference_image"])
        sparse, prompt_positions, dense_kv = self.encode_prompt(inputs)
        layers = self.supervision_layers if return_aux else []
        extra = {} if inputs.get("priors") is None else {"priors": inputs["priors"]}  # WorldMirror only
        bb = self.backbone(features, sparse, prompt_positions, dense_kv, return_layers=layers, **extra)
        reference, query, task = bb["reference_features"], bb["query_features"], bb["task_tokens"]

        out = self._box_and_mask(self.bbox_head, self.mask_head, task, reference)
        views = (bb["features_with_special"][:, 0], bb["features_with_special"][:, 1])
        out.update(self._position_and_camera(task, reference, query, views))
        out.update(reference_features=reference, query_features=query, task_features=task, sparse_embeddings=sparse)

        if return_aux:
            aux: list[AuxOutputs] = []
            last = max(layers) if layers else None
            for layer in layers:
                inter = bb["intermediates"][layer]
                key = str(layer)
                entry: AuxOutputs = {"layer": layer}
                entry.update(self._box_and_mask(self.inter_bbox_heads[key], self.inter_mask_heads[key],
                                                inter["task_tokens"], inter["reference_patches"]))
                if layer != last:
                    inter_views = (inter["reference_view"], inter["query_view"]) if "query_view" in inter else None
                    entry.update(self._position_and_camera(inter["task_tokens"], inter["reference_patches"],
                                                           inter["query_patches"], inter_views))
                aux.append(entry)
            out["aux_outputs"] = aux

        query_mask = inputs.get("contrastive_query_mask")
        reference_mask = inputs.get("contrastive_reference_mask")
        if self.contrastive_head is not None and query_mask is not None and reference_mask is not None:
            update = inputs.get("contrastive_update", self.training or self.official_contrastive_eval_update)
            out["contrastive_loss"] = self.contrastive_head(reference, query, reference_mask, query_mask,
                                                            update=bool(update), ema_at=inputs.get("contrastive_ema_at"))
        return out

    # ------------------------------------------------------------------ optimisation
    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """The official three LR groups over trainable parameters: ``backbone`` (decoder, ``final_proj``, a
        trainable encoder), ``new_tokens`` (task / register tokens, intermediate projections, prompt
        projections, width projection, trainable SAM prompt parts), ``heads`` (everything else)."""
        groups: dict[str, list[nn.Parameter]] = {"backbone": [], "new_tokens": [], "heads": []}
        for name, param in self.named_parameters():
            if not param.requires_grad:
                continue
            if set(name.split(".")) & set(_NEW_TOKEN_KEYS) or name.startswith("prompt_encoder."):
                groups["new_tokens"].append(param)
            elif name.startswith("backbone."):
                groups["backbone"].append(param)
            else:
                groups["heads"].append(param)
        return groups


def build_gageo(size: str = "tiny", backbone: str = "pi3", image_size: int = 112, **overrides: Any) -> GAGeo:
    """Build the GAGeo network from size preset ``size`` (``tiny`` | ``small`` | ``base`` | ``large``; table in
    ``gageo.models.presets``) and backbone variant; ``overrides`` are ``GAGeo`` constructor arguments and win
    over the preset. ``large`` at ``image_size=518`` is the official checkpoint layout."""
    kwargs = preset_kwargs(size, backbone)
    kwargs.update(backbone=backbone, image_size=image_size)
    kwargs.update(overrides)
    return GAGeo(**kwargs)
