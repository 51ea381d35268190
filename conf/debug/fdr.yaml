# @package _global_
# `python train.py debug=fdr`: Lightning's fast_dev_run (1 train/val/test batch, no checkpoints).
defaults:
  - default

trainer:
  fast_dev_run: true
  detect_anomaly: true
