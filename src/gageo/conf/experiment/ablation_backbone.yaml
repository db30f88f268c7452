# @package _global_
# Backbone family: pi3 / VGGT / WorldMirror at a fixed budget.
#   python src/train.py +experiment=ablation_backbone -m
task_name: ablation_backbone
tags: [ablation, backbone]
hydra:
  sweeper:
    params:
      backbone: pi3,vggt,worldmirror
