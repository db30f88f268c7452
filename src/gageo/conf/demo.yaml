# Primary config of `python src/demo.py`: an interactive page to try a checkpoint (needs the demo extra:
# pip install -e ".[demo]").
#   python src/demo.py ckpt_path=outputs/train/runs/<timestamp>        (a run folder = its best checkpoint)
#   python src/demo.py ckpt_path=CKPT port=0 data_root=data/synthcity   (a free port; examples from elsewhere)
# The page: a gallery of examples from the test (seen) and unseen_test splits of the data folder, or your own
# query + satellite tile; prompt by a click (point), two clicks or x,y,w,h (box), or the example's mask; the
# answer drawn on the tile beside the ground truth, the position heatmap, score / IoU / camera / time fields,
# and a view that runs all three prompts on the same encoder features.
defaults:
  - _self_
  - paths: default
  - hydra: default
  - optional local: default

task_name: demo
hydra:
  job:
    name: demo  # the run folder's log is demo.log, whichever module holds the entry point
# a gageo .ckpt or run folder (outputs/train/runs/<timestamp>), a converted folder or an official GAGeo
# checkpoint; null: the page says how to get one (make train, or a one-epoch run) and takes a path (one
# under files_dir)
ckpt_path: null
# plain GAGeo / build_gageo arguments that override the checkpoint's (as in predict.yaml)
net: {}
allow_pickle: false
# auto = CUDA when available, else CPU
device: auto
# examples: the CMA-Loc-layout folder to read; null = the data folder the checkpoint's embedded config names
data_root: null
# the one server folder whose files the page may read (a checkpoint typed into the page); uploads are always
# allowed, nothing else is, and a path outside gets the same message as a missing one. null = the examples
# folder above. A checkpoint elsewhere is given here as ckpt_path= (not restricted), or allow its folder:
# files_dir=outputs
files_dir: null
splits: [test, unseen_test]
examples_per_split: 6
# served on host:port only (local); port 0 or null = a free port
host: 127.0.0.1
port: 7860
inbrowser: false
# pixels: height of the query / tile / heatmap images on the page, of the gallery thumbnails
display_height: 320
thumbnail_height: 96
# images whose encoder features are kept (per file, least recently used dropped first)
cache_size: 64
