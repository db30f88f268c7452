# @package _global_
# Zero-shot ground->drone (paper, University-1652 style; here SynthCity's triplets): the drone view takes
# the satellite slot, point prompts only; reports G->D mAcc / mIoU for the seen and unseen triplets.
#   python src/eval.py +experiment=zeroshot_g2d ckpt_path=<run>/checkpoints/last.ckpt
task_name: zeroshot_g2d
tags: [zeroshot, g2d]
data:
  test_splits: {}
  triplets:
    seen: triplets/seen_triplets.json
    unseen: triplets/unseen_triplets.json
# keys merged over the data config embedded in the checkpoint
eval_data_overrides:
  test_splits: {}
  triplets: ${data.triplets}
