# @package model.net
# Deep supervision on (official `use_deep_supervision: true`): intermediate box / mask (and pose) heads at
# the size preset's supervision layers for this backbone (pair-layer indices in [0, depth/2 - 1]). The one
# place the layers are set; the criterion supervises what the network returns. Other layers:
# model.net.supervision_layers=[...] (with one model.criterion.supervision_weights entry per layer).
supervision_layers: ${gageo_preset:supervision_layers,${.size},${.backbone}}
