# @package _global_
# Tab. IV: the ablations on VOID-150 (paper_void150 hyperparameters), one job per row:
#   python train.py -m experiment=paper_ablation            # the five rows below
#   python train.py -m experiment=paper_ablation ablation='glob(*)' seed=1,2,3
#   vimd-report logs/paper_ablation/multiruns/<date> --table ablation
# Rows: lowres_l1 (L1, low-res), fullres_l1 (+ full-res), fullres_gru_l1 (+ GRU),
# full (+ Laplace uncertainty), gaussian (Gaussian NLL instead of Laplace).
defaults:
  - paper_void150

task_name: paper_ablation
tags: [paper, void150, ablation]

hydra:
  sweeper:
    params:
      ablation: lowres_l1,fullres_l1,fullres_gru_l1,full,gaussian
