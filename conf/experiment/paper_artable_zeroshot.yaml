# @package _global_
# Tab. V: zero-shot on AR Table (trained on TartanAir only), one minute per sequence, sparse
# points more than 8 cm off the ground truth removed; 0 vs 3 refinement iterations.
#   python eval.py experiment=paper_artable_zeroshot ckpt_path=<paper_tartanair run>/checkpoints/last.ckpt
#   python eval.py experiment=paper_artable_zeroshot model=sml ckpt_path=<sml tartanair run>/...
#   python eval.py experiment=paper_artable_zeroshot model=ga
# One run per table keeps the rows apart: add data.sequences=[table1] (or [table2]).
defaults:
  - override /data: ar_table
  - override /model: vimd_large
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
