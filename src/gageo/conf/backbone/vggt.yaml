# @package model.net
# Backbone variant (alternating-attention family); official weights via model.weights.backbone.
backbone: vggt
