# @package _global_
# Entry config of `python train.py`. Every group is a Hydra option: `python train.py model=sml data=void`.
defaults:
  - _self_
  - model: vimd
  - ablation: full
  - trainer: default
  # data after model and trainer: a dataset may size both (the synthetic demo does).
  - data: synthetic
  - logger: wandb
  - callbacks: default
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null

task_name: train
# Seed for python/numpy/torch and dataloader workers; `null` leaves them unseeded.
seed: 42
# Resume: a path, or `last` for <run dir>/checkpoints/last.ckpt.
ckpt_path: null
# Run the test split after training and write metrics.json.
test: true
tags: [dev]
