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
style: eval
train_style: crossview
raw_satellite_size: 1280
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
