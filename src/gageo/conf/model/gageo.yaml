# GAGeoLitModule and what it receives, instantiated as it stands (everything but `weights`): the network
# (`net`, assembled from its parts by the size group), the criterion (`criterion`, the `loss` group) and a
# metrics factory. The network groups (backbone, size, task_tokens, deep_supervision, contrastive_head)
# write into `net` (its parts and `net.settings`), the loss group into `criterion`. Learning rates are the official three groups (paper values here; the `scale` group sets
# the laptop values).
_target_: gageo.engine.lit_module.GAGeoLitModule

net:
  # the network (gageo.models.GAGeo) is assembled from its parts in conf/size/<size>.yaml; these are its
  # run-level settings, the same for every size (build_gageo's flat names; a run changes one with
  # model.net.settings.<name>=..., and the parts read it from here)
  settings:
    # the backbone group sets it, with the backbone part's class
    backbone: pi3
    image_size: ${data.image_size}
    # task tokens: object (box / mask queries; the task_tokens group) and position (heatmap) tokens
    num_object_tokens: 1
    num_position_tokens: 1
    # SAM prompt encoder width (null: none, no prompt projections) and mask-downscaling channels
    sam_embed_dim: 256
    mask_in_chans: 16
    # how the dense mask embedding enters the backbone: global_kv | global_qkv | pre_backbone
    mask_inject_mode: global_kv
    # the directional keep-mask that isolates prompts from the reference stream in global blocks
    use_global_attn_mask: true
    # the camera head's distance-to-target output and the geometric position read-out built on it (the
    # camera_readout group sets it: geometric); false: the official head, no extra output
    camera_distance: false
    # how the heatmap head makes a position logit from the position query and a reference patch: dot (the
    # official head: their plain dot product) | scaled_dot (over sqrt(width)) | cosine (cosine similarity
    # times a learnt scale started at 10); docs/camera_readout.md
    heatmap_logits: dot
    # the MoCo contrastive head (the contrastive_head group sets it, with the head)
    contrastive: true
    contrastive_momentum: 0.999
    contrastive_temperature: 0.07
    # under DDP: enqueue the MoCo keys of all processes (official GAGEO_CONTRASTIVE_ALL_GATHER) instead of
    # each process's own
    contrastive_all_gather: false
    contrastive_key_encoder_ema: official
    # the SAM2 parts of the prompt encoder train or not: as the image encoder (the size's freeze_encoder)
    freeze_prompt_encoder: ${.freeze_encoder}
    # the official quirks (one place documents them: gageo.models.gageo.QUIRKS); false: corrected
    official_prompt_rope: true
    official_camera_positions: true
    official_mask_resize: true
    official_contrastive_eval_update: true
    # blocks that recompute their activations in the backward pass (memory for compute; the official
    # recipe trains without): false | true (every decoder block, and the encoder's when it trains) |
    # [pair-layer indices] | {every: k} (pair-layers 0, k, 2k, ...); docs/training_memory.md
    activation_checkpointing: false
    # extra arguments of the backbone variant: in a config, put them on the backbone part instead
    # (+model.net.backbone.<name>=...); this stays null
    backbone_kwargs: null

metrics:
  _target_: gageo.metrics.GeoLocMetrics
  _partial_: true
  image_size: ${data.image_size}

optimizer:
  # AdamW over net.param_groups(): backbone / new_tokens / heads
  lr_backbone: 1.0e-5
  lr_new_tokens: 5.0e-4
  lr_heads: 1.0e-4
  weight_decay: 1.0e-4
  betas: [0.9, 0.999]
  # torch's fused AdamW kernel (the same update to float rounding; 3.4 ms vs 23.6 ms a step for the tiny
  # preset's 377 tensors on a CPU); off = the per-tensor loop the official recipe uses
  fused: false

scheduler:
  # per optimizer step: linear warm-up then cosine to 0 over the true number of optimizer steps
  warmup_epochs: 5

# validation uses one prompt type (official: point); test runs each of test_prompts
val_prompt: point
test_prompts: [point, box, mask]
# MoCo EMA steps of a validation epoch (docs/moco_ema.md): official = one step per val_moco_batch_size
# samples counted across the validation loaders (the official val_loader's batch is the training batch size;
# one per batch of ours would be eval_batch_size / batch_size times fewer) and none in Lightning's sanity
# check, which the official loop does not have | per_batch = one per validation batch, sanity check included
val_moco_updates: official
val_moco_batch_size: ${data.batch_size}
# test / eval phase precision: 32-true (official evaluate_cmaloc.py: float32 weights, no autocast,
# whatever the training precision) | trainer (under the trainer's precision, e.g. bf16-mixed)
test_precision: 32-true
# official quirk: LR schedule length floor(batches per epoch / accumulation) x epochs (the cosine goes on
# past it); false: the true number of optimizer steps, clamped at 0
official_schedule_length: true
# non-finite guard: a non-finite loss or gradient skips the step; this many in a row stop the run
max_consecutive_nonfinite: 5
# compile the network in place (keeps state_dict keys)
compile: false
# per-step RNG seeding and training prompt-type draws
seed: ${oc.select:seed,42}

# official weights (local paths; nothing is downloaded; gageo.weights.load_pretrained). null = none.
#   encoder: DINOv2 checkpoint (or any file holding it); backbone: the variant's official file (pi3
#   model.safetensors / VGGT model.pt / WorldMirror model.safetensors); sam2: sam2.1_hiera_*.pt;
#   gageo: a whole GAGeo checkpoint (official mp_rank_00_model_states.pt or converted), loaded last.
weights:
  encoder: null
  backbone: null
  sam2: null
  gageo: null
  load_camera_head: true
  # follows the run's one opt-in, allow_pickle=true (weight files that safe loading refuses; trusted only)
  allow_pickle: ${oc.select:allow_pickle,false}
  # Training a frozen encoder needs its weights (gageo.engine.validation.check_training_weights): where
  # model.net.settings.freeze_encoder is true (presets small / base / large, and scale=paper at every size; tiny,
  # the laptop default, trains its own encoder), the run refuses to start without the DINOv2 encoder
  # (encoder, or backbone: every backbone file carries it), the SAM2.1 prompt encoder (sam2) when it is
  # frozen too, and at size=large the backbone file; gageo (or resuming from ckpt_path) covers all.
  # true: train from random weights anyway, with a WARNING (CPU rehearsals of the recipe; numbers mean nothing)
  allow_random_encoders: false
