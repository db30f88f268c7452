# @package model.net
# Size preset (see gageo.models.build_gageo).
size: base
