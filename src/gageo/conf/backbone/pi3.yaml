# @package model.net
# Backbone variant (alternating-attention family): the backbone part's class; official weights via
# model.weights.backbone. What a size changes for this variant: conf/size/backbone/<size>_pi3.yaml.
settings:
  backbone: pi3
backbone:
  _target_: gageo.models.backbones.pi3.Pi3Backbone
