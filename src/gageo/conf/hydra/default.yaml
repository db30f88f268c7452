# Run and sweep folders: outputs/<task_name>/runs/<timestamp> and
# outputs/<task_name>/multiruns/<timestamp>/<job.num> (task_name is checked to be one folder name).
# No chdir; plain logging (no extra plugins).
# gageo_new_dir creates the folder when Hydra first reads it, atomically: a run started in the same second as
# another gets <timestamp>_1 (_2, ...), never the other's folder; a sweep's jobs share their one sweep folder.
run:
  dir: ${gageo_new_dir:outputs/${gageo_run_name:${task_name}}/runs/${now:%Y-%m-%d_%H-%M-%S}}
sweep:
  dir: ${gageo_new_dir:outputs/${gageo_run_name:${task_name}}/multiruns/${now:%Y-%m-%d_%H-%M-%S}}
  subdir: ${hydra.job.num}
job:
  chdir: false
