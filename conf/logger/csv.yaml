# Plain CSV files: <run dir>/csv/version_0/metrics.csv (no images).
csv:
  _target_: lightning.pytorch.loggers.csv_logs.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  prefix: ""
