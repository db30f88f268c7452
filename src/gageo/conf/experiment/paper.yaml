# @package _global_
# The paper's main training run (single run): python src/train.py +experiment=paper
defaults:
  - override /scale: paper

task_name: paper
tags: [paper]
