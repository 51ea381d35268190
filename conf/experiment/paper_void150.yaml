# @package _global_
# Tab. I: VIMD on VOID-150 with the paper's hyperparameters (Sec. IV): AdamW (0.9, 0.999),
# lr 1e-4, weight decay 1e-3, StepLR x0.5 every 8 epochs, 25 epochs, batch 8, DPT-Hybrid prior
# at 224x384, 150 sparse points.
#   python train.py experiment=paper_void150                        # VIMD (Ours)
#   python train.py experiment=paper_void150 model=sml              # the SML baseline
#   python eval.py  experiment=paper_void150 model=ga               # the GA row
# The paper trained on 2 GPUs: add `trainer=ddp data.batch_size=4` for a global batch of 8.
defaults:
  - override /data: void
  - override /model: vimd_large
  - override /model/backbone: dpt_hybrid
  - override /trainer: gpu

task_name: paper_void150
tags: [paper, void150]
seed: 42

data:
  density: 150
  batch_size: 8
optim:
  lr: 1.0e-4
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
  check_val_every_n_epoch: 1
