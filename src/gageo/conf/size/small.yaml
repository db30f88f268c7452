# @package model.net
# Size preset; supervision_layers (pair-layer indices in [0, depth/2 - 1]) come from the preset.
size: small
supervision_layers: ${gageo_preset:supervision_layers,${.size},${.backbone}}
