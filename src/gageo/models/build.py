"""``build_gageo``: the GAGeo network built from flat settings (a size preset, a backbone variant, overrides).

The factory of every caller that holds flat settings rather than built parts: Python users
(``build_gageo("tiny", image_size=112)``), ``gageo_config.json`` folders (``save_pretrained``, converted
official checkpoints), checkpoints whose stored ``model.net`` is the earlier flat ``build_gageo`` node, and the
official-weights converter. It builds the parts in the order, and with the arguments, that the official
layout's random initialisation follows (backbone, prompt encoder, box, mask, heatmap, camera, contrastive,
then the intermediate heads), so a seed gives the same weights as before the network was assembled from
parts; ``conf/size/<size>.yaml`` composes the same parts from the same numbers. The settings are recorded on
the network (``net.settings``, every flat setting, JSON-ready), which is what ``save_pretrained`` writes.
"""

from __future__ import annotations

from typing import Any

from gageo.models.backbones import get_backbone_class
from gageo.models.gageo import GAGeo
from gageo.models.heads import (
    BoxHead,
    ContrastiveHead,
    HeatmapHead,
    IntermediateHeads,
    MaskHead,
    Pi3CameraHead,
)
from gageo.models.presets import settings_of
from gageo.models.prompt_encoder import PromptEncoder

__all__ = ["build_gageo"]


def build_gageo(size: str = "tiny", backbone: str = "pi3", image_size: int = 112, **overrides: Any) -> GAGeo:
    """Build the GAGeo network from size preset ``size`` (``tiny`` | ``small`` | ``base`` | ``large``; table in
    ``gageo.models.presets``) and backbone variant; ``overrides`` are flat settings (``presets.SETTINGS``) and
    win over the preset. ``large`` at ``image_size=518`` is the official checkpoint layout."""
    s = settings_of(size, backbone, image_size, **overrides)
    if s["image_size"] % s["patch_size"]:
        raise ValueError(f"image_size {s['image_size']} must be a multiple of patch_size {s['patch_size']}")
    if s["num_object_tokens"] < 1 or s["num_position_tokens"] < 1:
        raise ValueError("num_object_tokens and num_position_tokens must be >= 1")
    width, feature = s["embed_dim"], 2 * s["embed_dim"]
    head_dim = s["head_dim"] or feature
    layers = sorted(set(int(x) for x in s["supervision_layers"]))

    parts: dict[str, Any] = {}
    parts["backbone"] = get_backbone_class(s["backbone"])(
        encoder_dim=s["encoder_dim"], encoder_depth=s["encoder_depth"], encoder_heads=s["encoder_heads"],
        embed_dim=width, depth=s["depth"], num_heads=s["num_heads"], patch_size=s["patch_size"],
        pos_embed_grid=s["pos_embed_grid"], num_object_tokens=s["num_object_tokens"],
        num_position_tokens=s["num_position_tokens"], supervision_layers=layers,
        mask_inject_mode=s["mask_inject_mode"], use_global_attn_mask=s["use_global_attn_mask"],
        freeze_encoder=s["freeze_encoder"], layerscale_init=s["decoder_layerscale_init"],
        activation_checkpointing=s["activation_checkpointing"], **(s["backbone_kwargs"] or {}),
    )
    parts["prompt_encoder"] = PromptEncoder.for_image(
        width, s["image_size"], s["patch_size"], mask_in_chans=s["mask_in_chans"], sam_embed_dim=s["sam_embed_dim"],
        official_mask_resize=s["official_mask_resize"], freeze_sam_parts=s["freeze_prompt_encoder"],
    )
    parts["box_head"] = BoxHead(feature, head_dim)
    parts["mask_head"] = MaskHead(feature, head_dim)
    parts["heatmap_head"] = HeatmapHead(feature, logits=s["heatmap_logits"])
    parts["camera_head"] = Pi3CameraHead(
        feature, width, s["camera_heads"] or max(1, width // 64), s["camera_out_dim"], s["camera_depth"],
        official_positions=s["official_camera_positions"], distance_output=s["camera_distance"],
    )
    parts["contrastive_head"] = ContrastiveHead(
        feature, s["contrastive_proj_dim"], s["contrastive_queue_size"], s["contrastive_momentum"],
        s["contrastive_temperature"], s["contrastive_all_gather"], s["contrastive_key_encoder_ema"],
    ) if s["contrastive"] else None
    parts["intermediate_heads"] = IntermediateHeads(layers, feature, head_dim)
    return GAGeo(**parts, official_prompt_rope=s["official_prompt_rope"],
                 official_contrastive_eval_update=s["official_contrastive_eval_update"], settings=s)
