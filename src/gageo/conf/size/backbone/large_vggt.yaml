# @package model.net
# What size=large changes for backbone=vggt (chosen by common.yaml from the size and backbone choices): the
# official VGGT aggregator has 24 frame / global pairs (48 blocks) where pi3 has 18, and its weights only
# load at that depth; the deep-supervision layers sit at the same relative depths as pi3's [4, 11, 17] of
# 18 (Inferred: the paper does not say which layers it supervised for this backbone).
settings:
  depth: 48
  supervision_layers: [5, 15, 23]
