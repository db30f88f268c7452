# CSV metrics in <run>/csv/version_0/metrics.csv (offline default).
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  prefix: ""
