# @package model.net
# Deep supervision on: keeps the size preset's supervision_layers.
