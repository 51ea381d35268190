# @package _global_
# Tab. V: zero-shot on AR Table (trained on TartanAir only), one minute per sequence, sparse
# points more than 8 cm off the ground truth removed; 0 vs 3 refinement iterations.
#   python eval.py experiment=paper_artable_zeroshot ckpt_path=<paper_tartanair run>/checkpoints/last.ckpt
#   python eval.py experiment=paper_artable_zeroshot model=sml ckpt_path=<sml tartanair run>/...
#   python eval.py experiment=paper_artable_zeroshot model=ga
# Pick the sequence with data.sequences=[table1] (one run per table keeps the rows apart).
defaults:
  - override /data: artable
  - override /model: vimd
  - override /model/backbone: dpt_hybrid

task_name: paper_artable_zeroshot
tags: [paper, artable, zeroshot]
seed: 42

data:
  batch_size: 8
  sparse_outlier_m: 0.08
optim:
  lr: 1.0e-5
model:
  backbone:
    input_hw: [224, 384]
eval:
  reduction: [0]
  pose_noise: [[0.0, 0.0]]
  # Tab. V compares "Ours (0 iter)" and "Ours (3 iter)" from one checkpoint.
  iters: [0, 3]
  uncertainty: true
