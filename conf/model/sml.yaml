# VI-Depth's ScaleMapLearner retrained in our framework: `python train.py model=sml`.
defaults:
  - backbone: precomputed
  - _self_

_target_: vimd.lightning.DepthModule
method_name: sml
# Present so every ablation composes with model=sml; SML has no iterations/uncertainty head
# (a likelihood loss then falls back to L1 with a warning, see vimd.models.losses).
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
  _target_: vimd.models.sml.SMLModel
  depth_predictor: dpt_hybrid   # selects the input-normalisation constants (sml.md Sec. 7)
  density: 150
  min_pred: ${..min_depth}
  max_pred: ${..max_depth}
  working_hw: [288, 384]
  # Official VI-Depth checkpoint (local file, loaded strictly) or null to train from scratch.
  checkpoint: null
  # Local ImageNet weights of the EfficientNet-Lite3 encoder (used when checkpoint is null).
  pretrained_encoder: null
  norm_stats: null
  allow_pickle: false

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
