# @package _global_
# Area-search evaluation on SynthCity's unseen cities, for the search primary config (src/search.py):
#   python src/search.py +experiment=search_eval ckpt_path=<run>/checkpoints/last.ckpt search_eval.data_root=DIR
# Each unseen city's orthophoto is searched with its unseen_test queries; top-1 / top-5 hit rate (footprint
# IoU >= hit_iou), centre distance and camera error in metres, heading error, and time per km² in each
# precision. The orthophotos are written into data_root/geo/ when missing (the default data works as is).
task_name: search_eval
tags: [search]
mode: eval
precision: fp32
# one thread: timings on a shared CPU are then not at the mercy of OpenMP spin-waits (see docs/search.md)
num_threads: 1
search_eval:
  # a SynthCity folder (the checkpoint's data: its config_resolved.yaml says where and with which settings)
  data_root: ${paths.data_dir}/synthcity
  setups: [ground, drone]
  # point | box | mask (the records' mono_point / mono_bbox / mono_segmentation)
  prompt: point
  # records per city and setup, evenly spaced (null = all)
  max_queries_per_city: 25
  precisions: [fp32, bf16]
  hit_iou: 0.5
  # optional prior: radius around the true camera moved by prior_error_m in a seeded random direction
  prior_radius_m: null
  prior_error_m: 20.0
  seed: 0
  # overview PNGs (ground truth in green) of the first queries
  overviews: 4
