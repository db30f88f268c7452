# @package model.net
# Official checkpoint layout (18 pair-layers); official deep-supervision layers.
size: large
supervision_layers: [4, 11, 17]
