# @package model.net
# Deep supervision on (official `use_deep_supervision: true`): intermediate box / mask (and pose) heads at
# the size's supervision layers for this backbone (model.net.settings.supervision_layers, set by
# conf/size/<size>.yaml and conf/size/backbone/; pair-layer indices in [0, depth/2 - 1]). The criterion
# supervises what the network returns. Other layers: model.net.settings.supervision_layers=[...] (with one
# model.criterion.supervision_weights entry per layer). Nothing to change here: the size's layers stand.
{}
