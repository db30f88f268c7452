# @package model.net
# Backbone variant (alternating-attention family): the backbone part's class; official weights via
# model.weights.backbone. What a size changes for this variant: conf/size/backbone/<size>_worldmirror.yaml.
settings:
  backbone: worldmirror
backbone:
  _target_: gageo.models.backbones.worldmirror.WorldMirrorBackbone
