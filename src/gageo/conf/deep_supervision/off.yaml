# @package model.net
# Deep supervision off (official `use_deep_supervision: false`): no intermediate heads or projections.
settings:
  supervision_layers: []
