# DeepSpeed ZeRO stage 2 with bf16 weights: the official multi-GPU recipe (scripts/train.sh launches
# Accelerate with configs/accelerate_deepspeed_zero2.yaml: zero_stage 2, mixed_precision bf16, gradient
# clipping 1.0), and the one the released checkpoint and the paper's numbers come from. Needs the
# `deepspeed` package and CUDA GPUs (Lightning's DeepSpeedStrategy refuses any other accelerator).
#   python src/train.py scale=paper trainer=deepspeed
#
# How it differs from trainer=ddp (bf16-mixed):
#   * ddp keeps fp32 weights and runs the forward under bf16 autocast (matmuls / convs in bf16, the rest
#     in fp32); gradients, all-reduce and the AdamW step are fp32; every rank holds the whole optimizer.
#   * deepspeed casts the module's parameters to bf16 and keeps the fp32 master copy only inside the
#     ZeRO-2 optimizer, sharded across ranks with the gradients (bf16 reduce-scatter). There is no
#     autocast: the forward runs in bf16 throughout, on bf16 inputs (Lightning casts the batch's float
#     tensors). `data_types.buffer_dtype: bf16` also casts the floating buffers (the MoCo queue, the
#     image mean / std, the prompt encoder's Gaussian matrix), as the official DeepSpeed 0.18.6 did with
#     `module.bfloat16()`; newer DeepSpeed (0.20.3 checked) casts only parameters unless told so, and
#     0.18 ignores the key.
#     The MoCo key encoder is a parameter set, so it is bf16 in both DeepSpeed versions.
#   * Lightning writes DeepSpeed checkpoints as folders of shards (no CheckpointIO plugin); turn one into
#     a single file with lightning.pytorch.utilities.deepspeed.convert_zero_checkpoint_to_fp32_state_dict.
# Gradient accumulation and clipping stay Trainer settings: Lightning writes accumulate_grad_batches into
# DeepSpeed's gradient_accumulation_steps (it refuses that key here) and clipping is by global norm only.
defaults:
  - default

accelerator: gpu
devices: 8
# under DeepSpeed, bf16-mixed means bf16 weights (the `bf16` block below), not autocast: Lightning's
# DeepSpeedPrecision only casts inputs and leaves the module cast to DeepSpeed
precision: bf16-mixed
strategy:
  # gageo's subclass: the loss divided once per accumulation, as in the official loop (gageo.engine.strategies)
  _target_: gageo.engine.strategies.DeepSpeedStrategy
  # the whole DeepSpeed config (Lightning then adds nothing but gradient_accumulation_steps and the
  # logging micro-batch size); like the official Accelerate config, only the ZeRO stage is set and the
  # rest of zero_optimization keeps DeepSpeed's defaults
  config:
    zero_optimization:
      stage: 2
    bf16:
      enabled: true
    data_types:
      buffer_dtype: bf16
    gradient_clipping: ${trainer.gradient_clip_val}
plugins: null
