# Weights & Biases, offline by default (sync later with `wandb sync`); needs the `wandb` extra.
wandb:
  _target_: lightning.pytorch.loggers.wandb.WandbLogger
  save_dir: ${paths.output_dir}
  offline: true
  project: gageo
  name: ${task_name}
  log_model: false
  tags: ${tags}
