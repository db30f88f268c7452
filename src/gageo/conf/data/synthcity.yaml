# SynthCity (embedded default): generated on first use into ${paths.data_dir}/synthcity (dataset version 1)
# or ${paths.data_dir}/synthcity_v<N> (version N) in the CMA-Loc layout and reused afterwards (settings
# fingerprint). Same reader as real CMA-Loc.
_target_: gageo.data.datamodule.GeoLocDataModule
root: ${gageo_synthcity_dir:${paths.data_dir},${oc.select:data.synthcity.version,1}}
image_size: 112
batch_size: 8
eval_batch_size: 16
num_workers: 0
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
val_splits: {seen: val}
test_splits: {seen: test, unseen: unseen_test}
fixed_prompt_type: null
# training prompt type per step, shared by the DDP ranks (official), or per batch from its samples: step | batch
prompt_draw: step
seed: ${seed}
# zero-shot ground->drone triplet JSONs (split name -> path relative to root); null = none
triplets: null
triplet_root: null
# generator settings (gageo.synthcity.SynthCitySettings); the query / crop size follow the model
synthcity:
  # dataset version: 1 = the original city (bit for bit as before) | 2 = with symmetry-breaking cues (a colour
  # per facade side with a roof trim to match, an off-centre roof structure and its shadow, a door and its
  # doorstep), so that a building's heading shows in both views (docs/synthcity.md) | 3 = version 2's cues
  # with one marked side (an accent on its facades and a wide roof band) in place of a hue per side, so that
  # the roof keeps its facades' colour. A folder of another version is refused, never replaced: each version
  # has its own default root
  version: 1
  seed: 0
  query_size: ${data.image_size}
  crop_size: ${data.image_size}
# zero-shot CVOGL / CVOGL-Seg test loaders (see experiment/zeroshot_cvogl); null = none
cvogl: null
