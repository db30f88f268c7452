# Primary config of `python src/search.py`: area search of a georeferenced orthophoto (docs/search.md).
#   one query:   python src/search.py ckpt_path=CKPT query=Q.jpg area=ORTHO.tif prompt.point=[x,y]
#                (or prompt.box=[x,y,w,h], or prompt.mask=MASK.png the size of the query)
#   with a prior: ... prior.x=E prior.y=N prior.radius_m=150   (map CRS; or prior.lon= prior.lat=)
#   many:        python src/search.py ckpt_path=CKPT queries=list.json area=ORTHO.tif   (or list.csv)
#   evaluation:  python src/search.py ckpt_path=CKPT +experiment=search_eval   (SynthCity unseen cities)
# Prompts are in ORIGINAL query pixels; answers are in the raster's map CRS (GeoJSON geometry in WGS84 with
# the native geometry beside it). Results go to ${output_dir}: result.geojson / result.json /
# result_overview.png (one query) or results.jsonl + <id>.geojson / <id>.json / <id>_overview.png, and
# search.log (the settings; per query the windows and seconds of each stage).
# queries file: JSON list of {"id"?, "query", "point": [x,y] | "box": [x,y,w,h] | "mask": "m.png",
# "prior"?: {"x", "y", "radius_m"}}, or CSV with columns id?, query, point_x, point_y | box_x, box_y, box_w,
# box_h | mask, prior_x?, prior_y?, prior_radius_m?. Relative paths are relative to that file.
defaults:
  - _self_
  - paths: default
  - hydra: default
  - optional local: default

task_name: search
# search | eval (eval: the SynthCity evaluation configured under search_eval; +experiment=search_eval)
mode: search
# a Lightning checkpoint of gageo's train job, a converted folder, or an official GAGeo checkpoint
ckpt_path: ???
net: {}
allow_pickle: false
device: cpu
# fp32 | bf16 (autocast; on a CPU only with native bf16, see gageo.utils.precision)
precision: fp32
# torch CPU threads (null = torch's default); 1 avoids OpenMP spin-waiting on a shared, busy machine
num_threads: null

query: null
area: null
# [low, high] raster values that map to 0..255 (null: uint8 as is; other types only when their values
# lie in [0, 1] or [0, 255], else refused: e.g. [0,4095] for 12-bit imagery). Nodata pixels read as black.
area_value_range: null
id: null
prompt:
  point: null
  box: null
  mask: null
queries: null
# optional search prior (a GPS fix): only the windows meeting the disc are run
prior:
  x: null
  y: null
  lon: null
  lat: null
  radius_m: null   # > 0

# every search.* value is checked before the checkpoint is loaded; a bad one is refused naming its key
# and the valid range (gageo.search.settings.SearchSettings); an unknown key is refused too
search:
  # ground resolution the model was trained at, metres per pixel of its input (null = SynthCity's
  # satellite GSD, tile_extent_m / raw_size = 0.75 m; CMA-Loc-trained weights: set it to their tiles' GSD)
  model_gsd_m: null
  # ground side of a window in metres (null = model input side x model_gsd_m, the training tile footprint)
  window_m: null
  # least overlap of neighbouring windows, as a fraction of a window: [0, 1); the step between windows is
  # floor(window_px x (1 - overlap)) raster pixels
  overlap: 0.5
  # step between neighbouring windows in metres (null = from overlap); > 0 and at most the window side
  # (checked against the raster: one raster pixel .. window_m), so no ground is left between windows
  stride_m: null
  # candidates returned (>= 1)
  top_k: 5
  # footprint IoU at which a window's answer is a duplicate of a better one (NMS): [0, 1]
  nms_iou: 0.3
  # windows per forward (>= 1)
  batch_size: 16
  # rasterio resampling from raster pixels to the model's (bilinear | average | nearest | cubic ...)
  resampling: bilinear
  # mask logit threshold (0 = probability 0.5)
  mask_threshold: 0.0
  # window encoder features kept across queries (LRU; >= 0)
  cache_windows: 4096
  # two-stage search: windows the coarse stage keeps for the full network (null or 0 = off: every window
  # goes through the full network, the exhaustive search; else a whole number >= 1; K >= the windows left
  # by the prior is the exhaustive search too). The coarse stage scores every window cheaply:
  coarse_top_k: null
  # encoder (DINOv2 patch tokens, cached per window: the query's prompt-region mean against every window
  # location, best cosine) | contrastive (the MoCo head's projections of self-paired backbone features:
  # one backbone pass per window and raster, cached; needs a network with a contrastive head)
  coarse_score: encoder
  # patches a side of the window locations compared with the query (1 = single patch tokens; >= 1, at
  # most the model's patch grid)
  coarse_pool: 1
  # "not found": candidates scoring below it are dropped (null = always return top_k; else in [0, 1]); a
  # query left with none reports found: false with its best score
  min_score: null
  # how the windows' answers are ordered before duplicates are merged: objectness (the best object query's
  # objectness) | objectness_and_coarse (its z-score over the query's windows + coarse_weight x the z-score
  # of the window's coarse_score, computed for every searched window even without a coarse stage; the
  # candidates' score, which min_score thresholds, stays the objectness)
  rank_by: objectness_and_coarse
  # the coarse score's weight in objectness_and_coarse (a number >= 0); 1.0 was chosen on the seen cities'
  # validation queries (docs/search.md)
  coarse_weight: 1.0
  # with a prior, objectness_and_coarse also adds prior_weight x the z-score of minus the distance from the
  # prior's centre to each answer's footprint (a number >= 0; 0 = the prior only limits the windows); 1.0
  # was chosen on the seen cities' validation queries (docs/search.md)
  prior_weight: 1.0

# batch mode and the evaluation: Lightning's predict loop (devices: N with strategy: ddp where available)
trainer:
  accelerator: cpu
  devices: 1
  strategy: auto

output_dir: ${paths.output_dir}
overview: true
overview_max_side: 1600
progress: true
