# @package _global_
# Entry config of `python train.py`. Every group is a Hydra option: `python train.py model=sml data=void`.
defaults:
  - _self_
  - model: vimd
  # An ablation applies only when named (`ablation=no_gru`): each model config owns its defaults.
  - ablation: null
  - trainer: default
  # data after model and trainer: a dataset may size both (the synthetic demo does).
  - data: synthetic
  - logger: wandb
  - callbacks: default
  - paths: default
  - hydra: default
  # The experiment named like the dataset, when there is one: `python train.py` (data=synthetic)
  # runs conf/experiment/synthetic.yaml, the demo's sizing (= experiment=demo). A dataset without
  # one (data=void) trains with the paper's schedule of conf/trainer/default.yaml; any
  # `experiment=...` on the command line replaces it.
  - optional experiment: ${data}
  - debug: null

task_name: train
# Seed for python/numpy/torch and dataloader workers; `null` leaves them unseeded.
seed: 42
# Resume: a path, or `last` for <run dir>/checkpoints/last.ckpt.
ckpt_path: null
# Run the test split after training and write metrics.json.
test: true
tags: [dev]
