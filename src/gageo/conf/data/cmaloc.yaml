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
# loader styles (gageo.data.cmaloc): the arithmetic of the official test loader (EvalDataset) or of its
# training / validation loader (CrossViewDataset)
style: official_test
train_style: official_train
val_style: official_train
# record without camera_position: null = per style (official_train: supervised raw-satellite centre,
# official_test: unsupervised) | default_centre | unsupervised
missing_camera: null
raw_satellite_size: 1280
# a record that fails validation (missing / broken image, bad RLE, NaN, box outside, ...): raise (stop at
# set-up, naming file, record and field) | skip (drop it; per file and reason in the run's data report,
# GeoLocDataModule.data_report()). On the command line: data.on_bad_record=skip
on_bad_record: raise
# record keys the reader does not know (e.g. a misspelled relative_roll): warn (one WARNING per file, each
# field with its count and the nearest known name; in the data report) | error (fatal, naming file, record
# and field)
unknown_fields: warn
# true: a validation split with no usable record (empty, all skipped, none of `setups`) is an error naming
# the file | false: it is left out with a WARNING; with no validation loader left, validation is off (no
# val/loss, no best checkpoint: the test phase after training uses the last weights)
require_validation: true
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
