# Primary config of `python src/predict.py`: run a checkpoint on your own image pairs.
#   single pair: python src/predict.py ckpt_path=CKPT query=Q.jpg reference=SAT.png prompt.point=[x,y]
#                (or prompt.box=[x,y,w,h], or prompt.mask=MASK.png the size of the query)
#   many pairs:  python src/predict.py ckpt_path=CKPT pairs=pairs.json   (or pairs.csv; see below)
# Prompts are in ORIGINAL query pixels; results are in ORIGINAL reference pixels (the model runs at its own
# resolution S and everything is scaled both ways). Results go to ${output_dir}: result.json (single) or
# results.jsonl (batch), <id>_overlay.png and <id>_mask.png.
# pairs file: JSON list of {"id"?, "query", "reference", "point": [x,y] | "box": [x,y,w,h] | "mask": "m.png"}
# or CSV with columns id?, query, reference, point_x, point_y | box_x, box_y, box_w, box_h | mask.
# Relative paths inside a pairs file are relative to that file.
defaults:
  - _self_
  - paths: default
  - hydra: default
  - optional local: default

task_name: predict
# a Lightning checkpoint of gageo's train job (model rebuilt from its embedded config), a folder converted by
# `python -m gageo.models.convert`, or an official GAGeo checkpoint (settings read off the weights)
ckpt_path: ???
# plain GAGeo / build_gageo arguments that override the checkpoint's (e.g. {image_size: 392}); weights that
# then do not fit are refused with the list of offending keys
net: {}
# unpickle a checkpoint that safe loading refuses (only for files you trust)
allow_pickle: false
# auto = CUDA when available, else CPU
device: cpu
# fp32 | bf16 | auto (bf16 autocast, several times faster on a CPU with AMX / AVX512-BF16; outputs within the
# tolerance stated in docs/precision.md of fp32). auto: time fp32 and, where native, bf16 on fixed inputs at
# the model's size and take the fastest whose outputs stay within the bounds of
# gageo/inference/runtime_choice.py; the choice is printed, written to ${output_dir}/runtime_choice.json
# and cached per machine / torch / network / size / threads, so the calibration runs once
precision: fp32
# precision=auto: calibrate again even when the cache has this machine's choice
runtime_auto_recalibrate: false
# precision=auto: the JSON file of cached choices (null: $XDG_CACHE_HOME/gageo/runtime_choice.json)
runtime_auto_cache: null

query: null
reference: null
id: null
prompt:
  point: null
  box: null
  mask: null
pairs: null

output_dir: ${paths.output_dir}
batch_size: 4
# reuse the frozen encoder's features of an image across pairs (cache by file)
cache_features: true
cache_size: 256
overlay: true
overlay_height: 384
save_mask_png: true
# mask logit threshold (0 = probability 0.5, the evaluator's rule)
mask_threshold: 0.0
progress: true
# batch mode: a bad pair (missing image, prompt outside the query...) gets {"id", ..., "error"} in the JSONL
# and the others go on; false = stop before running anything and name the bad record
skip_errors: false
