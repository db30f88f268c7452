# @package model.net
# Size preset (see gageo.models.build_gageo). supervision_layers are the deep-supervision layers
# (pair-layer indices in [0, depth/2 - 1]), read from the preset for this size and backbone; the
# criterion reads ${model.net.supervision_layers}. Override with model.net.supervision_layers=[...].
size: tiny
supervision_layers: ${gageo_preset:supervision_layers,${.size},${.backbone}}
