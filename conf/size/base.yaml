# @package model.net
# Size preset; supervision_layers are pair-layer indices in [0, depth/2 - 1].
size: base
supervision_layers: [3, 7, 11]
