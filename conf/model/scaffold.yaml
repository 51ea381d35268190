# GA x raw scale scaffold (no parameters, no training): `python eval.py model=scaffold`, the bar
# every learned model must clear. Robust variant: `model.aligner.outlier_threshold=0.15`.
defaults:
  - backbone: precomputed
  - _self_

_target_: vimd.lightning.DepthModule
method_name: scaffold
# Present so every ablation composes with model=scaffold; it ignores them.
iterations: 0
uncertainty: false
min_depth: 0.1
max_depth: 8.0
sparse_min_depth: 0.2
sparse_max_depth: 5.0
eval_min_depth: 0.2
eval_max_depth: 5.0
use_gt_poses: false

# GA + scale scaffold in front of the net (vimd.alignment.SparseAligner): `model.aligner.method=
# ls|huber|ransac`, `model.aligner.outlier_threshold=0.15` drops knots failing a local median
# test on their log ratios (null: every knot, as VI-Depth).
aligner:
  _target_: vimd.alignment.SparseAligner
  method: ls
  sparse_min_depth: ${..sparse_min_depth}
  sparse_max_depth: ${..sparse_max_depth}
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  outlier_threshold: null
  outlier_neighbours: 8

net:
  _target_: vimd.models.ga_scaffold.ScaffoldModel
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  working_hw: [288, 384]

loss:
  _target_: vimd.models.losses.DepthLoss
  kind: l1
  gamma: 0.85
  supervision: full
  min_depth: 0.1
  max_depth: 5.0
  eps: 1.0e-3
  lowres_gt: min
  unmasked_mean: null
  missing_log_var: l1

# Kept for a uniform config shape; DepthModule.configure_optimizers returns None (no parameters).
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: ${optim.lr}
  betas: [0.9, 0.999]
  weight_decay: 1.0e-3

scheduler:
  _target_: torch.optim.lr_scheduler.StepLR
  _partial_: true
  step_size: 8
  gamma: 0.5
