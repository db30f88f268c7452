# Run and sweep folders: outputs/<task_name>/runs/<timestamp> and
# outputs/<task_name>/multiruns/<timestamp>/<job.num> (task_name is checked to be one folder name).
# No chdir; plain logging (no extra plugins).
run:
  dir: outputs/${gageo_run_name:${task_name}}/runs/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: outputs/${gageo_run_name:${task_name}}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
