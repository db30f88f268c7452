# @package _global_
# Area-search evaluation on SynthCity's unseen cities, for the search primary config (src/search.py):
#   python src/search.py +experiment=search_eval ckpt_path=<run>/checkpoints/last.ckpt search_eval.data_root=DIR
#   three seeds at once: ckpt_path=[A.ckpt,B.ckpt,C.ckpt] (every number then as mean ± std over them)
# Each unseen city's orthophoto is searched with its unseen_test queries; top-1 / top-5 / top-10 hit rate
# (footprint IoU >= hit_iou) beside the random-chance rate, the coarse stage's recall@K (with
# search.coarse_top_k), centre distance and camera error in metres, heading error, seconds per query and per
# km² for each stage, each precision and each prior setting; and the "not found" trade-off (false-positive
# rate on another city's orthophoto against the hit rate, per min_score). The orthophotos are written into
# data_root/geo/ when missing (the default data works as is). 1 km² rasters: generate the data with
# `python -m gageo.synthcity generate out=DIR geotiff=true unseen_city_size_m=1000` and point data_root at it.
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
  # prior settings, each run in turn: null = no prior (the whole city), else a radius in metres around the
  # true camera moved by prior_error_m in a seeded random direction
  prior_radius_m: [null, 60]
  prior_error_m: 20.0
  seed: 0
  # "not found": search every query also on the next unseen city's orthophoto (no prior; needs >= 2 unseen
  # cities) and report, for each min_score threshold (null = none), the share that still returns a candidate
  false_positive: true
  # (fine steps from 0.5: a checkpoint trained with presence=target_free_tiles scores 0.47-0.60 at the 1x budget)
  min_scores: [null, 0.5, 0.525, 0.55, 0.575, 0.6, 0.65, 0.7, 0.9, 0.99]
  # overview PNGs (ground truth in green) of the first queries
  overviews: 4
