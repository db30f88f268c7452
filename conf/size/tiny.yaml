# @package model.net
# Size preset (see gageo.models.build_gageo). supervision_layers are the deep-supervision layers
# (pair-layer indices in [0, depth/2 - 1]); the criterion reads ${model.net.supervision_layers}.
size: tiny
supervision_layers: [1, 2, 3]
