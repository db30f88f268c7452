# Qualitative grid after testing: per (split/setup loader, prompt type) one PNG of
# (query with prompt | reference with ground truth | reference with prediction), also logged to
# TensorBoard when that logger is on.
qualitative_grid:
  _target_: gageo.viz.callback.QualitativeGridCallback
  num_samples: 8
  prompt_types: null   # null = model.test_prompts
  stages: [test]       # add val for per-epoch grids
  dirpath: ${paths.output_dir}/qualitative
  cell: 192
  log_images: true
