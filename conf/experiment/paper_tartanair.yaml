# @package _global_
# Tab. III: VIMD on TartanAir v1 (70/30 split over Easy and Hard, simulated IMU + VIO), with the
# paper's hyperparameters: AdamW lr 1e-5, weight decay 1e-3, StepLR 8/0.5, 25 epochs, batch 8,
# DPT-Hybrid at 224x384.
#   python train.py experiment=paper_tartanair                      # VIMD (Ours)
#   python train.py experiment=paper_tartanair model=sml            # SML re-trained on TartanAir
#   python eval.py  experiment=paper_tartanair model=ga             # the GA row
defaults:
  - override /data: tartanair
  - override /model: vimd_large
  - override /model/backbone: dpt_hybrid
  - override /trainer: gpu

task_name: paper_tartanair
tags: [paper, tartanair]
seed: 42

data:
  batch_size: 8
optim:
  lr: 1.0e-5
model:
  backbone:
    input_hw: [224, 384]
  optimizer:
    lr: ${optim.lr}
    betas: [0.9, 0.999]
    weight_decay: 1.0e-3
  scheduler:
    step_size: 8
    gamma: 0.5
trainer:
  max_epochs: 25
