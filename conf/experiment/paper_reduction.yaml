# @package _global_
# Tab. II: VOID-150 with 0/10/50/80 % of the sparse points removed (seeded per image), GA vs
# SML vs Ours, from the paper_void150 checkpoints. One eval job covers every level:
#   python eval.py experiment=paper_reduction model=ga   hydra.run.dir=logs/paper_reduction/ga
#   python eval.py experiment=paper_reduction model=sml  ckpt_path=<sml run> hydra.run.dir=logs/paper_reduction/sml
#   python eval.py experiment=paper_reduction ckpt_path=<vimd run> hydra.run.dir=logs/paper_reduction/vimd
#   vimd-report logs/paper_reduction --table reduction
defaults:
  - override /data: void
  - override /model: vimd_large
  - override /model/backbone: dpt_hybrid

task_name: paper_reduction
tags: [paper, void150, reduction]
seed: 42

data:
  density: 150
  batch_size: 8
optim:
  lr: 1.0e-4
model:
  backbone:
    input_hw: [224, 384]
eval:
  reduction: [0, 10, 50, 80]
  pose_noise: [[0.0, 0.0]]
  iters: null
  uncertainty: true
