# Real CMA-Loc (research/datasets_metrics.md §1.2-1.4) from a local folder with json/ and urban/.
# Set the path once, e.g. in conf/local/default.yaml:  data: {root: /datasets/CMA-Loc}
_target_: gageo.data.datamodule.GeoLocDataModule
root: ${paths.data_dir}/cmaloc
image_size: 518
batch_size: 3
eval_batch_size: 8
num_workers: 8
prefetch_factor: 4
setups: [d2s, g2s]
train_samples_per_epoch: null
# loader styles (gageo.data.cmaloc): test = the paper-test EvalDataset; train / val = CrossViewDataset
style: eval
train_style: crossview
val_style: crossview
# record without camera_position: null = per style (crossview: supervised raw-satellite centre,
# eval: unsupervised) | default_centre | unsupervised
missing_camera: null
raw_satellite_size: 1280
# set-up image check: header (format, size and end marker; no pixel decoding) | decode (full decode,
# also catches corrupt data inside a file) | none. Checked once, by local rank 0 in prepare_data.
image_check: header
# where check results persist (keyed by file size + mtime): true = <root>/.gageo_cache/ (falls back to
# ~/.cache/gageo when the root is read-only) | a folder | false = check every run
image_check_cache: true
# image-check threads (null: usable CPUs, at most 8); raise it on a network filesystem
image_check_threads: null
val_splits: {seen: val}
test_splits: {seen: test, unseen: unseen_test}
fixed_prompt_type: null
# training prompt type per step, shared by the DDP ranks (official), or per batch from its samples: step | batch
prompt_draw: step
seed: ${seed}
triplets: null
triplet_root: null
synthcity: null
cvogl: null
