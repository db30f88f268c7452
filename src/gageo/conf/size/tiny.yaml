# @package model.net
# Size preset (see gageo.models.build_gageo): widths, depths and, through the deep_supervision group, the
# preset's deep-supervision layers for this size and backbone.
size: tiny
