"""Size presets of the GAGeo network, nameable from a config (``model.size: tiny``).

``gageo.models.build_gageo(size="tiny", backbone="pi3", image_size=112, **overrides)`` builds :class:`GAGeo` from a
preset; ``overrides`` are plain ``GAGeo`` constructor arguments and win over the preset. ``large`` is the
official layout (its state_dict matches ``reference/gageo_state_dict.tsv``); the official code builds only
``large``, ours builds every size (a width projection ``backbone.encoder_proj`` exists only where encoder and
decoder widths differ). ``tiny`` is the CPU default: 112 px (8 x 8 patches), trainable encoder.

| preset | encoder (dim/depth/heads) | decoder (dim/blocks/heads) | supervision | camera (out/depth/heads) | head width | MoCo (proj/queue) | encoder frozen |
|---|---|---|---|---|---|---|---|
| tiny  | 64/2/4     | 96/8/4     | [1,2,3]    | 64/2/1    | 192  | 32/256     | no  |
| small | 384/12/6   | 384/24/6   | [3,7,11]   | 256/5/6   | 768  | 128/4096   | yes |
| base  | 768/12/12  | 768/24/12  | [3,7,11]   | 512/5/12  | 1536 | 256/8192   | yes |
| large | 1024/24/16 | 1024/36/16 | [4,11,17]  | 512/5/16  | 2048 | 256/16384  | yes |

Decoder LayerScale starts at π³'s 0.01 only at ``large``, where the decoder is initialised from π³'s
weights; ``tiny`` / ``small`` / ``base`` decoders are trained from scratch (no official weights exist at
those sizes), and at 0.01 their residual branches stay near zero for thousands of steps: the task tokens
then barely depend on the input and the box head predicts the mean box (measured on ``tiny``), so they
start at 1.0 as the DINOv2 encoder does.

All presets: patch 14, DINOv2 ``pos_embed`` stored for a 37 x 37 grid (interpolated to the image grid),
5 decoder registers, Qb = Qh = 1 task tokens, SAM prompt width 256 with ``mask_in_chans`` 16.
"""

from __future__ import annotations

from typing import Any

__all__ = ["BACKBONE_PRESETS", "PRESETS", "SIZES", "preset_kwargs"]

PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(
        encoder_dim=64, encoder_depth=2, encoder_heads=4, embed_dim=96, depth=8, num_heads=4,
        supervision_layers=(1, 2, 3), camera_out_dim=64, camera_depth=2, camera_heads=1,
        contrastive_proj_dim=32, contrastive_queue_size=256, freeze_encoder=False, decoder_layerscale_init=1.0,
    ),
    "small": dict(
        encoder_dim=384, encoder_depth=12, encoder_heads=6, embed_dim=384, depth=24, num_heads=6,
        supervision_layers=(3, 7, 11), camera_out_dim=256, camera_depth=5, camera_heads=6,
        contrastive_proj_dim=128, contrastive_queue_size=4096, freeze_encoder=True, decoder_layerscale_init=1.0,
    ),
    "base": dict(
        encoder_dim=768, encoder_depth=12, encoder_heads=12, embed_dim=768, depth=24, num_heads=12,
        supervision_layers=(3, 7, 11), camera_out_dim=512, camera_depth=5, camera_heads=12,
        contrastive_proj_dim=256, contrastive_queue_size=8192, freeze_encoder=True, decoder_layerscale_init=1.0,
    ),
    "large": dict(
        encoder_dim=1024, encoder_depth=24, encoder_heads=16, embed_dim=1024, depth=36, num_heads=16,
        supervision_layers=(4, 11, 17), camera_out_dim=512, camera_depth=5, camera_heads=16,
        contrastive_proj_dim=256, contrastive_queue_size=16384, freeze_encoder=True,
    ),
}
SIZES: tuple[str, ...] = tuple(PRESETS)

# Backbone-specific changes to a size preset. Official VGGT and WorldMirror aggregators have 24 frame /
# global pairs (48 blocks) where pi3 has 18; at ``large`` their weights only load at that depth. The
# deep-supervision layers are scaled to the same relative depths as pi3's [4, 11, 17] of 18 (Inferred:
# the paper does not say which layers it supervised for these backbones).
BACKBONE_PRESETS: dict[tuple[str, str], dict[str, Any]] = {
    ("large", "vggt"): dict(depth=48, supervision_layers=(5, 15, 23)),
    ("large", "worldmirror"): dict(depth=48, supervision_layers=(5, 15, 23)),
}


def preset_kwargs(size: str, backbone: str = "pi3") -> dict[str, Any]:
    """A copy of the ``GAGeo`` constructor arguments of preset ``size`` for backbone variant ``backbone``."""
    if size not in PRESETS:
        raise ValueError(f"unknown GAGeo size {size!r}; choose one of {SIZES}")
    kwargs = dict(PRESETS[size])
    kwargs.update(BACKBONE_PRESETS.get((size, backbone), {}))
    return kwargs


def preset_value(name: str, size: str, backbone: str = "pi3") -> Any:
    """One constructor argument of preset ``size`` for ``backbone`` (configs read it through the
    ``gageo_preset`` resolver, so the YAML files and ``build_gageo`` never disagree)."""
    kwargs = preset_kwargs(size, backbone)
    if name not in kwargs:
        raise KeyError(f"GAGeo preset {size!r} ({backbone}) has no argument {name!r}; it has {sorted(kwargs)}")
    value = kwargs[name]
    return list(value) if isinstance(value, tuple) else value
