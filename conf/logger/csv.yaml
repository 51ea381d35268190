# Plain CSV files: <run dir>/csv/version_0/train_log.csv (no images; the run dir's metrics.csv
# is the test table).
csv:
  _target_: vimd.workflow.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  prefix: ""
