# @package model.net
# Official checkpoint layout (pi3: 18 pair-layers, official deep-supervision layers [4, 11, 17]; VGGT /
# WorldMirror: 24 pair-layers, [5, 15, 23] at the same relative depths: see the deep_supervision group).
size: large
