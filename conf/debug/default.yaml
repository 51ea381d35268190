# @package _global_
# `python train.py debug=default`: one short CPU epoch with anomaly detection, no logger, and
# DEBUG logging, in logs/debug/.
defaults:
  - override /trainer: debug
  - override /logger: none

task_name: debug
tags: [debug]
data:
  num_workers: 0
hydra:
  job_logging:
    root:
      level: DEBUG
