# The config-group choices that the train and eval jobs share (each primary config includes this file
# after its own keys, so a group can override them): one group per experimental axis, then the trainer,
# callbacks, logger, folders and the scale preset. Change a default here, or on the command line.
defaults:
  - data: synthcity
  - model: gageo
  - size: tiny
  - backbone: pi3
  # what a size changes for a backbone variant (e.g. large_vggt: 48 blocks); most pairs change nothing
  - optional size/backbone: ${size}_${backbone}
  - prompt: all
  - task_tokens: obj1
  - deep_supervision: "on"
  - contrastive_head: "on"
  - loss: full
  # how the camera position is read out and supervised (heatmap_focal: the official recipe)
  - camera_readout: heatmap_focal
  # training tiles without the target, for presence (target_free_tiles: a departure from the paper, docs/search.md)
  - presence: "off"
  - trainer: cpu
  - callbacks: default
  - logger: csv
  - paths: default
  - hydra: default
  - scale: laptop
  - optional local: default
  - debug: null
