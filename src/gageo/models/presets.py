"""The flat settings of the GAGeo network and its size presets: the vocabulary of ``build_gageo``.

``gageo.models.build_gageo(size="tiny", backbone="pi3", image_size=112, **overrides)`` builds :class:`GAGeo` from
parts sized by a preset; ``overrides`` are flat settings (the names of ``SETTINGS``) and win over the preset.
The same names are what ``save_pretrained`` writes (``gageo_config.json`` → ``gageo_kwargs``), what a stored
Lightning checkpoint's old ``model.net`` node holds, and ``model.net.settings`` of today's configs, whose
``conf/size/<size>.yaml`` files hold these numbers too (``tests/test_configs.py`` checks that the two agree for
every size and backbone). ``large`` is the official layout (its state_dict matches
``reference/gageo_state_dict.tsv``); the official code builds only ``large``, ours builds every size (a width
projection ``backbone.encoder_proj`` exists only where encoder and decoder widths differ). ``tiny`` is the CPU
default: 112 px (8 x 8 patches), trainable encoder.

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

__all__ = ["BACKBONE_PRESETS", "DEFAULTS", "PRESETS", "SETTINGS", "SIZES", "preset_kwargs", "settings_of",
           "upgrade_settings"]

# Every flat setting: (type as the settings file checker reads it, default). The defaults are the official
# layout (``large``, 518 px, pi3) and are what a setting left out of an earlier gageo's ``gageo_kwargs`` meant.
SETTINGS: dict[str, tuple[str, Any]] = {
    "size": ("str", "large"),
    "backbone": ("str", "pi3"),            # pi3 | vggt | worldmirror
    "image_size": ("int", 518),            # S, a multiple of patch_size
    "patch_size": ("int", 14),
    "encoder_dim": ("int", 1024),
    "encoder_depth": ("int", 24),
    "encoder_heads": ("int", 16),
    "pos_embed_grid": ("int", 37),         # grid of the stored DINOv2 pos_embed (interpolated to S / patch)
    "embed_dim": ("int", 1024),            # decoder width C (features and task tokens come out at 2C)
    "depth": ("int", 36),                  # decoder blocks, two per pair-layer
    "num_heads": ("int", 16),
    "head_dim": ("int | None", None),      # hidden width of the box / mask MLPs; None: 2C
    "num_object_tokens": ("int", 1),
    "num_position_tokens": ("int", 1),
    "supervision_layers": ("Sequence[int]", [4, 11, 17]),  # pair-layers; empty: no deep supervision
    "camera_out_dim": ("int", 512),
    "camera_depth": ("int", 5),
    "camera_heads": ("int | None", None),  # None: C // 64
    "camera_distance": ("bool", False),    # the camera head's distance output (geometric read-out)
    "heatmap_logits": ("str", "dot"),      # dot (official) | scaled_dot | cosine (models.heads.heatmap)
    "sam_embed_dim": ("int | None", 256),  # None: no SAM width, no prompt projections
    "mask_in_chans": ("int", 16),
    "mask_inject_mode": ("str", "global_kv"),  # global_kv | global_qkv | pre_backbone
    "use_global_attn_mask": ("bool", True),
    "contrastive": ("bool", True),
    "contrastive_proj_dim": ("int", 256),
    "contrastive_queue_size": ("int", 16384),
    "contrastive_momentum": ("float", 0.999),
    "contrastive_temperature": ("float", 0.07),
    "contrastive_all_gather": ("bool", False),
    "contrastive_key_encoder_ema": ("str", "official"),  # official | fp32_master (docs/moco_ema.md)
    "freeze_encoder": ("bool", True),
    "freeze_prompt_encoder": ("bool | None", None),  # the SAM parts; None: as freeze_encoder
    "official_prompt_rope": ("bool", True),
    "official_camera_positions": ("bool", True),
    "official_mask_resize": ("bool", True),
    "official_contrastive_eval_update": ("bool", True),
    # which blocks recompute in the backward: true | false | [pair-layers] | {every: k} (models.checkpointing)
    "activation_checkpointing": ("bool | str | Sequence[int] | dict", False),
    "decoder_layerscale_init": ("float", 0.01),
    "backbone_kwargs": ("dict | None", None),  # extra arguments of the backbone variant
}
DEFAULTS: dict[str, Any] = {name: default for name, (_, default) in SETTINGS.items()}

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
    """A copy of the settings that preset ``size`` sets for backbone variant ``backbone``."""
    if size not in PRESETS:
        raise ValueError(f"unknown GAGeo size {size!r}; choose one of {SIZES}")
    kwargs = dict(PRESETS[size])
    kwargs.update(BACKBONE_PRESETS.get((size, backbone), {}))
    return kwargs


def settings_of(size: str = "tiny", backbone: str = "pi3", image_size: int = 112, **overrides: Any) -> dict[str, Any]:
    """Every flat setting of ``build_gageo(size, backbone, image_size, **overrides)``, JSON-ready (lists, not
    tuples): the defaults, then the preset, then the arguments (``freeze_prompt_encoder`` None becomes the
    value it stands for). An unknown name is refused, naming it."""
    unknown = sorted(set(overrides) - set(SETTINGS))
    if unknown:
        raise TypeError(f"build_gageo: unknown setting(s) {unknown}; the settings are {sorted(SETTINGS)}")
    settings = {**DEFAULTS, **preset_kwargs(size, backbone), "size": size, "backbone": backbone,
                "image_size": image_size, **overrides}
    if settings["freeze_prompt_encoder"] is None:  # recorded as built: the SAM parts follow the encoder
        settings["freeze_prompt_encoder"] = settings["freeze_encoder"]
    return {k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()}


def upgrade_settings(settings: dict) -> dict:
    """Flat settings as an earlier gageo stored them in today's form. ``deep_supervision=False`` is
    ``supervision_layers=[]``. Settings without ``size`` are ``GAGeo`` constructor arguments of an earlier
    gageo (``gageo_config.json``, converted folders): what they leave out meant the constructor's defaults,
    the official layout, so those are spelt out (``size`` alone would fill them from a preset, which differs:
    VGGT at ``large`` has 48 blocks where the constructor defaulted to 36). A stored node with a
    ``_target_`` (a checkpoint's ``model.net``, ``build_gageo``'s form) keeps its own defaults."""
    settings = dict(settings)
    if "deep_supervision" in settings:
        if not settings.pop("deep_supervision"):
            settings["supervision_layers"] = []
    if "size" not in settings and "_target_" not in settings:
        settings = {**DEFAULTS, **settings}
    return settings
