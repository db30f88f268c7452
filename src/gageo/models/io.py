"""The network's inputs and outputs, typed and documented once, and the one place inputs are built.

``NetInputs`` is what ``GAGeo.forward`` reads and ``NetOutputs`` what it returns (``AuxOutputs`` per
supervised layer); both are ``TypedDict`` s, so they are plain dicts at run time (``torch.export``,
DeepSpeed and the criterion see no wrapper). Every caller that runs the network (the LitModule, the
qualitative grids, the predictor, the area search, the exporter) builds its inputs with
:func:`net_inputs` or :func:`batch_net_inputs`.

Conventions (S = ``image_size``, P = S / patch, Qb / Qh = object / position tokens, C = ``embed_dim``):
images [B,3,S,S] RGB in [0,1]; prompts in S x S query pixels (point [B,2] xy, box [B,4] xywh, mask
[B,1,H,W] {0,1}); boxes normalised cxcywh; positions normalised xy in the reference; rotations
R_refᵀ·R_query; angles in radians.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypedDict

import torch
from torch import Tensor

from gageo.constants import PROMPT_TYPES

__all__ = ["PROMPT_TYPES", "NetInputs", "NetOutputs", "AuxOutputs", "prompt_key", "net_inputs",
           "batch_net_inputs"]

_PROMPT_ALIASES = {"point": "point", "box": "box", "bbox": "box", "mask": "mask"}


class NetInputs(TypedDict, total=False):
    """``GAGeo.forward`` inputs. Required: ``query_image``, ``reference_image``, ``prompt_type`` and the
    prompt of that type; the rest is optional."""

    query_image: Tensor  # [B,3,S,S]
    reference_image: Tensor  # [B,3,S,S]
    prompt_type: str  # "point" | "box" | "mask" ("bbox" accepted)
    prompt_point: Tensor  # [B,2] (x, y) px
    prompt_box: Tensor  # [B,4] (x, y, w, h) px
    prompt_mask: Tensor  # [B,1,H,W] {0,1}
    encoder_features: dict[str, Tensor]  # from GAGeo.encode: skip the encoder
    priors: dict[str, Tensor]  # WorldMirror geometry priors
    contrastive_query_mask: Tensor  # [B,1,H,W]: with the reference mask, the MoCo loss is computed
    contrastive_reference_mask: Tensor  # [B,1,H,W]
    # the MoCo state update of this call (default: in training, and in eval per official_contrastive_eval_update)
    contrastive_update: bool
    # positions in the batch before which the key encoder takes an EMA step (default [0]; ContrastiveHead)
    contrastive_ema_at: list[int]
    # bool [B]: the samples whose reference shows the object (has_target); the others add no MoCo query / key
    contrastive_samples: Tensor


class AuxOutputs(TypedDict, total=False):
    """One supervised layer's predictions (``NetOutputs['aux_outputs']``); the last supervised layer has
    no pose entries (``heatmap_logits`` ... ``roll``)."""

    layer: int
    pred_boxes: Tensor
    class_logits: Tensor
    bbox_scores: Tensor
    mask_logits: Tensor
    iou_pred: Tensor
    heatmap_logits: Tensor
    heatmap: Tensor
    position: Tensor
    soft_argmax_position: Tensor
    camera_distance: Tensor
    rotation_matrix: Tensor
    yaw: Tensor
    pitch: Tensor
    roll: Tensor


class NetOutputs(TypedDict, total=False):
    """``GAGeo.forward`` outputs (official names)."""

    pred_boxes: Tensor  # [B,Qb,4] normalised cxcywh
    class_logits: Tensor  # [B,Qb,1]
    bbox_scores: Tensor  # [B,Qb] sigmoid of class_logits
    mask_logits: Tensor  # [B,Qb,S,S]
    iou_pred: Tensor  # [B,Qb]
    heatmap_logits: Tensor  # [B,P,P]
    heatmap: Tensor  # [B,S,S]
    position: Tensor  # [B,2] normalised (x, y) of the query camera in the reference
    # geometric read-out only (camera head with distance_output): the heatmap's soft-argmax, and the
    # ground distance camera -> target in tile sides; ``position`` is then the geometric one
    soft_argmax_position: Tensor  # [B,2]
    camera_distance: Tensor  # [B]
    rotation_matrix: Tensor  # [B,3,3]
    yaw: Tensor  # [B] radians (ZYX)
    pitch: Tensor
    roll: Tensor
    reference_features: Tensor  # [B,P²,2C]
    query_features: Tensor  # [B,P²,2C]
    task_features: Tensor  # [B,Qb+Qh,2C]
    sparse_embeddings: Tensor  # [B,K,C] (K = 2 for point and box, 0 for mask)
    contrastive_loss: Tensor  # scalar, only with both contrastive masks
    aux_outputs: list[AuxOutputs]  # increasing layer, when return_aux


def canonical_prompt_type(prompt_type: Any) -> str | None:
    """``"point" | "box" | "mask"`` for a prompt type name (``"bbox"`` is ``"box"``); None if unknown."""
    return _PROMPT_ALIASES.get(prompt_type) if isinstance(prompt_type, str) else None


def prompt_key(prompt_type: str) -> str:
    """The input key of a prompt type's tensor (``prompt_point`` / ``prompt_box`` / ``prompt_mask``)."""
    kind = canonical_prompt_type(prompt_type)
    if kind is None:
        raise ValueError(f"prompt_type must be one of {PROMPT_TYPES}, got {prompt_type!r}")
    return f"prompt_{kind}"


def net_inputs(query_image: Tensor, reference_image: Tensor, prompt_type: str, prompt: Tensor, *,
               encoder_features: Mapping[str, Tensor] | None = None,
               contrastive_masks: tuple[Tensor, Tensor] | None = None) -> NetInputs:
    """The network's inputs for one prompt type; ``contrastive_masks`` = (query mask, reference mask)."""
    inputs: NetInputs = {"query_image": query_image, "reference_image": reference_image,
                         "prompt_type": prompt_type}
    inputs[prompt_key(prompt_type)] = prompt  # type: ignore[literal-required]
    if encoder_features is not None:
        inputs["encoder_features"] = encoder_features  # type: ignore[typeddict-item]  (shared, not copied)
    if contrastive_masks is not None:
        inputs["contrastive_query_mask"], inputs["contrastive_reference_mask"] = contrastive_masks
    return inputs


def batch_net_inputs(batch: Mapping[str, Any], prompt_type: str, *,
                     encoder_features: Mapping[str, Tensor] | None = None,
                     with_contrastive: bool = False) -> NetInputs:
    """The network's inputs from a collated batch (``gageo.data.schema``) for one prompt type; with
    ``with_contrastive`` the MoCo masks are the batch's prompt mask and target mask (official)."""
    key = prompt_key(prompt_type)
    if key not in batch:
        raise KeyError(f"the batch has no {key!r} for prompt type {prompt_type!r}")
    masks = (batch["prompt_mask"], batch["target_mask"]) if with_contrastive else None
    inputs = net_inputs(batch["query_image"], batch["reference_image"], prompt_type, batch[key],
                        encoder_features=encoder_features, contrastive_masks=masks)
    flags = batch.get("has_target")
    if with_contrastive and flags is not None and not bool(torch.as_tensor(flags).all()):
        # target-free training windows (gageo.data.presence): no object in the reference to contrast
        inputs["contrastive_samples"] = torch.as_tensor(flags).bool()
    return inputs
