# One GPU; everything else as conf/trainer/default.yaml. Mixed precision is an option:
# `trainer.precision=16-mixed`.
defaults:
  - default

accelerator: gpu
devices: 1
benchmark: true
