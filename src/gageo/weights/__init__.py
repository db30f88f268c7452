"""Weights and checkpoints: every file a GAGeo network is initialised or rebuilt from goes through here.

Layers, each on the one below: ``errors`` (``WeightsError``, the base of every weight / checkpoint error),
``reader`` (the one safe reader of torch and safetensors files: ``weights_only=True``, ``allow_pickle`` the
one opt-in), ``checked`` (the checked load: key maps, allow-lists, ``LoadReport``), ``official`` (the
official GAGeo checkpoint), ``sources`` (π³, VGGT, WorldMirror, SAM2.1 and DINOv2 files as data, one loader
for them all, ``load_pretrained`` for a config's ``model.weights.*``), ``conversion`` (settings read off the
weights, ``convert_gageo_checkpoint``; ``python -m gageo.models.convert`` is its command line). Rebuilding a
whole network from any checkpoint (``load_network``) sits above the network, in ``gageo.inference.network``.
Nothing is downloaded.
"""

from gageo.weights.checked import KeyMap, KeyRule, LoadReport, load_mapped_state_dict, map_keys
from gageo.weights.conversion import (
    CONVERTED_CONFIG_NAME,
    CONVERTED_WEIGHTS_NAME,
    convert_gageo_checkpoint,
    infer_gageo_settings,
    task_token_split_from_config,
)
from gageo.weights.errors import CheckpointFileError, CheckpointReadError, UnsafeCheckpointError, WeightsError
from gageo.weights.official import (
    GAGEO_CHECKPOINT_NAMES,
    OFFICIAL_RUN_CONFIG_NAME,
    find_official_run_config,
    load_gageo_checkpoint,
    read_gageo_checkpoint,
    resolve_gageo_checkpoint,
)
from gageo.weights.reader import (
    ALLOW_PICKLE_OPT_IN,
    WeightsSource,
    is_deepspeed_checkpoint,
    load_torch_file,
    read_tensors,
    read_weights_file,
    resolve_checkpoint,
    verify_checkpoint,
)
from gageo.weights.sources import (
    BACKBONE_FILE_MARKERS,
    BACKBONE_SOURCES,
    PI3_DROPPED,
    PI3_KEY_MAP,
    SAM2_KEY_MAP,
    SOURCES,
    VGGT_DROPPED,
    VGGT_KEY_MAP,
    WORLDMIRROR_DROPPED,
    WORLDMIRROR_KEY_MAP,
    SourceSpec,
    load_backbone_weights,
    load_encoder_weights,
    load_pi3_weights,
    load_pretrained,
    load_sam2_prompt_encoder_weights,
    load_source_weights,
    load_vggt_weights,
    load_worldmirror_weights,
)

__all__ = [
    # errors
    "CheckpointFileError", "CheckpointReadError", "UnsafeCheckpointError", "WeightsError",
    # reading files
    "ALLOW_PICKLE_OPT_IN", "WeightsSource", "is_deepspeed_checkpoint", "load_torch_file", "read_tensors",
    "read_weights_file", "resolve_checkpoint", "verify_checkpoint",
    # the checked load
    "KeyMap", "KeyRule", "LoadReport", "load_mapped_state_dict", "map_keys",
    # official sources
    "BACKBONE_FILE_MARKERS", "BACKBONE_SOURCES", "PI3_DROPPED", "PI3_KEY_MAP", "SAM2_KEY_MAP", "SOURCES",
    "SourceSpec", "VGGT_DROPPED", "VGGT_KEY_MAP", "WORLDMIRROR_DROPPED", "WORLDMIRROR_KEY_MAP",
    "load_backbone_weights", "load_encoder_weights", "load_pi3_weights", "load_pretrained",
    "load_sam2_prompt_encoder_weights", "load_source_weights", "load_vggt_weights", "load_worldmirror_weights",
    # the official GAGeo checkpoint
    "GAGEO_CHECKPOINT_NAMES", "OFFICIAL_RUN_CONFIG_NAME", "find_official_run_config", "load_gageo_checkpoint",
    "read_gageo_checkpoint", "resolve_gageo_checkpoint",
    # conversion
    "CONVERTED_CONFIG_NAME", "CONVERTED_WEIGHTS_NAME", "convert_gageo_checkpoint", "infer_gageo_settings",
    "task_token_split_from_config",
]
