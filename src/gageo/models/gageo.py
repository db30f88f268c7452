"""The GAGeo network: frozen image encoder + SAM2-style prompt encoder + alternating-attention backbone + heads.

One forward localises the prompted query-view object in the reference (satellite) image (box + mask) and
predicts the query camera's position (pixel heatmap, soft-argmax) and rotation relative to the reference.
State-dict names mirror the official ``CrossViewLocalizer`` checkpoint (manifest
``reference/gageo_state_dict.tsv``) without its ``backbone.masked_blocks.*`` aliases: ``backbone.*``,
``prompt_encoder.*``, ``bbox_head``, ``mask_head``, ``heatmap_head``, ``camera_head``, ``contrastive_head``,
``inter_bbox_heads.{l}``, ``inter_mask_heads.{l}``.

Official quirks: each is one option whose default reproduces the official checkpoint's behaviour and whose
alternative is the corrected one (the single place they are documented is ``QUIRKS`` below); two are the
forward's own constructor flags, the others options of the part they change (``build_gageo`` and the configs
take all four by these names).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from gageo.models.backbones.base import GeoBackbone
from gageo.models.checkpointing import normalize_checkpointing
from gageo.models.heads import (
    BoxHead,
    ContrastiveHead,
    HeatmapHead,
    IntermediateHeads,
    MaskHead,
    Pi3CameraHead,
)
from gageo.models.heads.camera import geometric_camera_position
from gageo.models.io import PROMPT_TYPES, AuxOutputs, NetInputs, NetOutputs, canonical_prompt_type
from gageo.models.prompt_encoder import PromptEncoder

__all__ = ["DEEP_SUPERVISION_KEYS", "GAGeo", "QUIRKS", "prompt_coords", "prompt_rope_positions"]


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

# State-dict prefixes of the deep-supervision parts (the per-layer box / mask heads and the backbone's
# projections of its intermediate layers): only ``forward(return_aux=True)``, i.e. training, reads them, so a
# network built with ``supervision_layers=[]`` for inference leaves them out (``gageo.inference.network``).
DEEP_SUPERVISION_KEYS = ("inter_bbox_heads.", "inter_mask_heads.", "backbone.intermediate_projs.")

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


def _check_parts(backbone: GeoBackbone, prompt_encoder: PromptEncoder, box_head: BoxHead, mask_head: MaskHead,
                 heatmap_head: HeatmapHead, camera_head: Pi3CameraHead, contrastive_head: ContrastiveHead | None,
                 intermediate_heads: IntermediateHeads) -> None:
    """Refuse parts that do not fit together, naming the part and both sizes."""
    width, feature = backbone.embed_dim, 2 * backbone.embed_dim
    if prompt_encoder.embed_dim != width:
        raise ValueError(f"GAGeo parts: prompt_encoder.embed_dim {prompt_encoder.embed_dim} differs from the "
                         f"backbone width embed_dim {width} (prompt tokens join the backbone's query stream)")
    image = prompt_encoder.input_image_size
    grid = tuple(prompt_encoder.image_embedding_size)
    if image[0] != image[1] or image[0] % backbone.patch_size or grid != (image[0] // backbone.patch_size,) * 2:
        raise ValueError(f"GAGeo parts: the prompt encoder is for {image[0]}x{image[1]} images on a {grid} grid, "
                         f"which is not a square image cut into the backbone's {backbone.patch_size}-pixel patches")
    widths = {"box_head": box_head.class_embed.in_features, "mask_head": mask_head.in_dim,
              "heatmap_head": heatmap_head.query_to_weight.in_features,
              "camera_head": camera_head.camera_decoder.projects.in_features,
              "intermediate_heads": intermediate_heads.in_dim}
    if contrastive_head is not None:
        widths["contrastive_head"] = contrastive_head.encoder_q[0].in_features
    wrong = {name: got for name, got in widths.items() if got != feature}
    if wrong:
        raise ValueError(f"GAGeo parts: the heads read the backbone's features of width 2 x embed_dim = {feature}; "
                         f"these are built for another width: {wrong}")
    if intermediate_heads.layers != list(backbone.supervision_layers):
        raise ValueError(f"GAGeo parts: intermediate_heads are for layers {intermediate_heads.layers} but the "
                         f"backbone supervises (projects) layers {list(backbone.supervision_layers)}: one box / mask "
                         "head pair per supervised layer")



def _check_record(settings: Mapping[str, Any], built: Mapping[str, Any]) -> None:
    """The record must describe the parts it comes with (``save_pretrained`` rebuilds from it): a config
    that changed a part directly, or a group that set a part without its setting, is refused here."""
    def recorded(k: str) -> Any:  # the record's value in the form the parts keep
        if k == "supervision_layers":
            return sorted(settings[k])
        if k == "activation_checkpointing":
            return normalize_checkpointing(settings[k])
        return settings[k]

    wrong = {k: (settings[k], v) for k, v in built.items() if k in settings and recorded(k) != v}
    if wrong:
        details = ", ".join(f"{k}={a!r} but the parts have {b!r}" for k, (a, b) in wrong.items())
        raise ValueError(f"GAGeo settings disagree with the parts: {details} (in a config, set "
                         "model.net.settings.<name>: the parts read it from there)")

class GAGeo(nn.Module):
    """GAGeo network (pure ``nn.Module``; knows nothing of configs), assembled from built parts.

    Parts: ``backbone`` (a :class:`GeoBackbone`: image encoder, alternating-attention decoder, task tokens,
    projections to the head width 2C), ``prompt_encoder`` (:class:`PromptEncoder`), the heads ``box_head``,
    ``mask_head``, ``heatmap_head``, ``camera_head`` (:class:`Pi3CameraHead`; its ``official_positions`` is the
    quirk ``official_camera_positions``), ``contrastive_head`` (MoCo; None: no contrastive loss) and
    ``intermediate_heads`` (:class:`IntermediateHeads`, one box / mask head pair per supervised backbone
    layer; None: no deep supervision). Sizes (image size, patch, grid, width, supervised layers, task
    tokens) are read from the parts, and the constructor checks that they fit together. Two quirk flags of
    ``QUIRKS`` are the forward's own: ``official_prompt_rope``, ``official_contrastive_eval_update``.
    ``settings`` (optional) records the flat settings the parts were built from (``build_gageo``'s names;
    what ``save_pretrained`` writes and ``build_gageo(**settings)`` rebuilds); nothing is built from it.
    ``gageo.models.build_gageo`` builds the parts from a size preset; a config composes them
    (``conf/size/<size>.yaml``).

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
        backbone: GeoBackbone,
        prompt_encoder: PromptEncoder,
        box_head: BoxHead,
        mask_head: MaskHead,
        heatmap_head: HeatmapHead,
        camera_head: Pi3CameraHead,
        contrastive_head: ContrastiveHead | None = None,
        intermediate_heads: IntermediateHeads | None = None,
        official_prompt_rope: bool = True,
        official_contrastive_eval_update: bool = True,
        settings: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        intermediate_heads = intermediate_heads or IntermediateHeads([], 2 * backbone.embed_dim)
        _check_parts(backbone, prompt_encoder, box_head, mask_head, heatmap_head, camera_head, contrastive_head,
                     intermediate_heads)
        image_size = prompt_encoder.input_image_size[0]
        self.image_size: int = image_size
        self.patch_size: int = backbone.patch_size
        self.grid: int = image_size // backbone.patch_size
        self.embed_dim: int = backbone.embed_dim
        self.num_object_tokens: int = backbone.num_object_tokens
        self.num_position_tokens: int = backbone.num_position_tokens
        self.supervision_layers: list[int] = list(backbone.supervision_layers)
        self.official_prompt_rope = official_prompt_rope
        self.official_camera_positions = camera_head.official_positions
        self.official_contrastive_eval_update = official_contrastive_eval_update
        self.backbone_name = backbone.name
        self.freeze_prompt_encoder = prompt_encoder.freeze_sam_parts
        # the flat settings the parts were built from, JSON-ready (a record: see the class docstring)
        self.settings: dict[str, Any] | None = (
            None if settings is None else {k: list(v) if isinstance(v, tuple) else v for k, v in dict(settings).items()}
        )
        if self.settings is not None:
            _check_record(self.settings, {
                "backbone": backbone.name, "image_size": image_size, "patch_size": backbone.patch_size,
                "embed_dim": backbone.embed_dim, "depth": 2 * backbone.num_pair_layers,
                "num_object_tokens": backbone.num_object_tokens, "num_position_tokens": backbone.num_position_tokens,
                "supervision_layers": list(backbone.supervision_layers), "contrastive": contrastive_head is not None,
                "freeze_encoder": backbone.freeze_encoder, "freeze_prompt_encoder": prompt_encoder.freeze_sam_parts,
                "activation_checkpointing": backbone.activation_checkpointing,
                "official_prompt_rope": official_prompt_rope, "official_camera_positions": camera_head.official_positions,
                "camera_distance": camera_head.distance_output,
                "heatmap_logits": heatmap_head.logits,
                "official_mask_resize": not prompt_encoder.mask_resize_antialias,
                "official_contrastive_eval_update": official_contrastive_eval_update,
            })

        self.backbone = backbone
        self.prompt_encoder = prompt_encoder
        self.bbox_head = box_head  # the official checkpoint's names
        self.mask_head = mask_head
        self.heatmap_head = heatmap_head
        self.camera_head = camera_head
        self.contrastive_head = contrastive_head
        self.inter_bbox_heads = intermediate_heads.box
        self.inter_mask_heads = intermediate_heads.mask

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

    @staticmethod
    def _geometric_readout(entry: dict) -> None:
        """With a distance output (the geometric read-out), ``position`` becomes the camera placed behind
        the most confident query's box centre, opposite the predicted heading; the heatmap's soft-argmax
        stays as ``soft_argmax_position``. Without one, nothing changes."""
        if "camera_distance" not in entry:
            return
        boxes = entry["pred_boxes"]  # [B,Q,4] normalised cxcywh
        if boxes.shape[1] == 1:
            centre = boxes[:, 0, :2]
        else:  # the query the evaluation reads (gageo.postprocess: the highest objectness)
            best = entry["class_logits"][..., 0].argmax(dim=1)
            centre = boxes[torch.arange(boxes.shape[0], device=boxes.device), best, :2]
        entry["soft_argmax_position"] = entry["position"]
        entry["position"] = geometric_camera_position(centre, entry["rotation_matrix"], entry["camera_distance"])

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
        self._geometric_readout(out)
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
                    self._geometric_readout(entry)
                aux.append(entry)
            out["aux_outputs"] = aux

        query_mask = inputs.get("contrastive_query_mask")
        reference_mask = inputs.get("contrastive_reference_mask")
        if self.contrastive_head is not None and query_mask is not None and reference_mask is not None:
            update = inputs.get("contrastive_update", self.training or self.official_contrastive_eval_update)
            out["contrastive_loss"] = self.contrastive_head(reference, query, reference_mask, query_mask,
                                                            update=bool(update), ema_at=inputs.get("contrastive_ema_at"),
                                                            samples=inputs.get("contrastive_samples"))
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
