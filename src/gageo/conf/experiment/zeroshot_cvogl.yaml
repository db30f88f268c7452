# @package _global_
# Zero-shot CVOGL / CVOGL-Seg (research/datasets_metrics.md §1.10): point prompts only, no pose; the
# panorama queries become 90° pinhole views (gageo.data.cvogl). Loaders are named <split>/<setup>
# (val/g2s = CVOGL_SVI, val/d2s = CVOGL_DroneAerial, ...). CVOGL-Seg masks are used when the sibling
# folder CVOGL-Seg exists (else filled boxes). The mean-box baseline comes from the checkpoint's
# training data.
#   python src/eval.py +experiment=zeroshot_cvogl ckpt_path=... data.cvogl.root=/datasets/CVOGL
task_name: zeroshot_cvogl
tags: [zeroshot, cvogl]
data:
  test_splits: {}
  cvogl:
    root: ${paths.data_dir}/CVOGL
    subsets: [CVOGL_SVI, CVOGL_DroneAerial]
    splits: [val, test]
eval_data_overrides:
  test_splits: {}
  cvogl: ${data.cvogl}
