# @package model.net
# GAGeo tiny, the CPU default (seconds per step): 112 px at laptop scale, a trainable encoder, decoder
# LayerScale 1.0 (trained from scratch; see gageo.models.presets).
#
# The network assembled from its parts, each a `_target_` node (the backbone group names the backbone's
# class). `settings` holds every number of this size once, under gageo.models.build_gageo's flat names
# (the same table as gageo.models.presets; tests/test_configs.py checks that the two agree); the run-level
# switches (image size, task tokens, contrastive options, quirks, ...) are in conf/model/gageo.yaml's
# net.settings. The parts read them by interpolation, so a run changes one in one place:
# model.net.settings.<name>=... (e.g. model.net.settings.supervision_layers=[2,9]). GAGeo keeps `settings`
# as its record (what save_pretrained writes) and checks it against the parts.
_target_: gageo.models.GAGeo
settings:
  size: tiny
  patch_size: 14
  encoder_dim: 64
  encoder_depth: 2
  encoder_heads: 4
  # the DINOv2 pos_embed is stored for a 37 x 37 grid and interpolated to the image's
  pos_embed_grid: 37
  # decoder width C; features and task tokens come out at 2C (the heads' in_dim below)
  embed_dim: 96
  # decoder blocks, two (frame + global) per pair-layer
  depth: 8
  num_heads: 4
  # hidden width of the box / mask MLPs; null: the feature width 2C
  head_dim: null
  # deep supervision (pair-layer indices in [0, depth/2 - 1]); deep_supervision=off empties it
  supervision_layers: [1, 2, 3]
  camera_out_dim: 64
  camera_depth: 2
  camera_heads: 1
  contrastive_proj_dim: 32
  contrastive_queue_size: 256
  freeze_encoder: false
  decoder_layerscale_init: 1.0

backbone:
  # the backbone group names the variant's class (pi3 by default)
  _target_: gageo.models.backbones.pi3.Pi3Backbone
  encoder_dim: ${..settings.encoder_dim}
  encoder_depth: ${..settings.encoder_depth}
  encoder_heads: ${..settings.encoder_heads}
  embed_dim: ${..settings.embed_dim}
  depth: ${..settings.depth}
  num_heads: ${..settings.num_heads}
  patch_size: ${..settings.patch_size}
  pos_embed_grid: ${..settings.pos_embed_grid}
  num_object_tokens: ${..settings.num_object_tokens}
  num_position_tokens: ${..settings.num_position_tokens}
  supervision_layers: ${..settings.supervision_layers}
  mask_inject_mode: ${..settings.mask_inject_mode}
  use_global_attn_mask: ${..settings.use_global_attn_mask}
  layerscale_init: ${..settings.decoder_layerscale_init}
  freeze_encoder: ${..settings.freeze_encoder}
  activation_checkpointing: ${..settings.activation_checkpointing}

prompt_encoder:
  _target_: gageo.models.prompt_encoder.PromptEncoder.for_image
  embed_dim: ${..settings.embed_dim}
  image_size: ${..settings.image_size}
  patch_size: ${..settings.patch_size}
  mask_in_chans: ${..settings.mask_in_chans}
  sam_embed_dim: ${..settings.sam_embed_dim}
  official_mask_resize: ${..settings.official_mask_resize}
  freeze_sam_parts: ${..settings.freeze_prompt_encoder}

# the parts below are built in this order (the official one, so that a seed gives build_gageo's weights)
box_head:
  _target_: gageo.models.heads.BoxHead
  # the backbone's feature width 2C, written once here (the other heads read it)
  in_dim: 192
  hidden_dim: ${..settings.head_dim}

mask_head:
  _target_: gageo.models.heads.MaskHead
  in_dim: ${..box_head.in_dim}
  hidden_dim: ${..settings.head_dim}

heatmap_head:
  _target_: gageo.models.heads.HeatmapHead
  in_dim: ${..box_head.in_dim}
  logits: ${..settings.heatmap_logits}

camera_head:
  _target_: gageo.models.heads.Pi3CameraHead
  in_dim: ${..box_head.in_dim}
  dim: ${..settings.embed_dim}
  num_heads: ${..settings.camera_heads}
  out_dim: ${..settings.camera_out_dim}
  depth: ${..settings.camera_depth}
  official_positions: ${..settings.official_camera_positions}
  distance_output: ${..settings.camera_distance}

contrastive_head:
  _target_: gageo.models.heads.ContrastiveHead
  in_dim: ${..box_head.in_dim}
  proj_dim: ${..settings.contrastive_proj_dim}
  queue_size: ${..settings.contrastive_queue_size}
  momentum: ${..settings.contrastive_momentum}
  temperature: ${..settings.contrastive_temperature}
  all_gather: ${..settings.contrastive_all_gather}
  key_encoder_ema: ${..settings.contrastive_key_encoder_ema}

intermediate_heads:
  _target_: gageo.models.heads.IntermediateHeads
  layers: ${..settings.supervision_layers}
  in_dim: ${..box_head.in_dim}
  hidden_dim: ${..settings.head_dim}

official_prompt_rope: ${.settings.official_prompt_rope}
official_contrastive_eval_update: ${.settings.official_contrastive_eval_update}
