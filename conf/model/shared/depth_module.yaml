# What every model config shares (vimd.models.depth_module.DepthModule around a net): the depth
# ranges, the GA + scaffold front, the loss, optimiser and schedule. Each conf/model/<name>.yaml
# lists this file in its defaults (`shared/depth_module@_here_`) before `_self_` and sets its
# own `net` and what differs.
defaults:
  # The learning-rate schedule (conf/model/scheduler/): step (StepLR per epoch, the paper's) |
  # cosine (per optimiser step over trainer.max_steps): `model/scheduler=cosine`.
  - /model/scheduler@scheduler: step
  - _self_

_target_: vimd.models.depth_module.DepthModule
# Ablation switches live at this level so every model config has them (conf/ablation/*.yaml);
# models without iterations or an uncertainty head ignore them.
iterations: 0
uncertainty: false
# Prediction clamp (m), sparse-point range for GA/scaffold (m), metric GT range (m).
min_depth: 0.1
max_depth: 8.0
sparse_min_depth: 0.2
sparse_max_depth: 5.0
eval_min_depth: 0.2
eval_max_depth: 5.0
use_gt_poses: false
# Reference poses of training steps only (vio | gt | auto: gt where the data has it);
# evaluation keeps use_gt_poses's.
training_poses: vio
# With gt/auto: the share of training steps on exact poses, the rest on VIO poses.
training_gt_fraction: 1.0

# GA + scale scaffold in front of the net (vimd.ops.alignment.SparseAligner): `model.aligner.method=
# ls|huber|ransac`, `model.aligner.outlier_threshold=0.15` drops knots failing a local median
# test on their log ratios (null: every knot, as VI-Depth).
aligner:
  _target_: vimd.ops.alignment.SparseAligner
  method: ls
  sparse_min_depth: ${..sparse_min_depth}
  sparse_max_depth: ${..sparse_max_depth}
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  outlier_threshold: null
  outlier_neighbours: 8

loss:
  _target_: vimd.models.losses.DepthLoss
  kind: l1                # l1 | laplace | gaussian | l1_sequence
  gamma: 0.85
  supervision: full       # full | low
  min_depth: 0.1
  max_depth: 5.0
  eps: 1.0e-3
  lowres_gt: min          # min | nearest
  unmasked_mean: null     # null: true only for l1_sequence
  missing_log_var: l1     # l1 (warn and fall back) | error
  space: depth            # depth (paper) | inverse | log: what the L1 kinds compare

# Parameter-free models (ga, scaffold) keep it for a uniform shape; configure_optimizers then
# returns None.
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: ${optim.lr}
  betas: [0.9, 0.999]
  weight_decay: 1.0e-3
# When Lightning steps the schedule: epoch | step | null (the schedule's own: cosine per step,
# step per epoch).
scheduler_interval: null
