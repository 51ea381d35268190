# @package _global_
# Entry config of `python eval.py ckpt_path=... data=...`.
defaults:
  - _self_
  - data: synthetic
  - model: vimd
  - ablation: full
  - trainer: default
  - logger: none
  - callbacks: none
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null

task_name: eval
seed: 42
ckpt_path: null
tags: [eval]
