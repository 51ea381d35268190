# The VIMD refiner (paper defaults): `python train.py model=vimd`.
defaults:
  - backbone: precomputed
  # null | correspondence (conf/model/feature_loss/): an extra training loss on the encoder.
  - feature_loss: null
  - _self_

_target_: vimd.lightning.DepthModule
method_name: vimd
# Ablation switches live at this level so every model config has them (conf/ablation/*.yaml).
iterations: 3
uncertainty: true
# Prediction clamp (m), sparse-point range for GA/scaffold (m), metric GT range (m).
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
  # 0.25: knots whose log ratio is 0.25 (28 %) off their 8 neighbours' median are dropped.
  outlier_threshold: 0.25
  outlier_neighbours: 8

net:
  _target_: vimd.models.refiner.VIMDRefiner
  working_hw: [288, 384]
  iterations: ${..iterations}
  cost: cosine            # cosine | sqdiff
  feature_dim: 64
  hidden_dim: 128
  context_dim: 32         # 64 = research code
  proj_dim: 32            # 128 = research code
  num_refs: 2
  detach: true
  uncertainty: ${..uncertainty}
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  # Local ImageNet weights of the ResNet-18 trunk (e.g. ${paths.weights_dir}/resnet18.a1_in1k.safetensors);
  # null = random init. Nothing is downloaded.
  pretrained_path: null
  feature_model: resnet18
  ga_mean: 0.729
  ga_std: 0.210
  scaffold_mean: 0.404
  scaffold_std: 0.117
  context_norm: batch
  upsample_intermediate: false
  channels_last: true
  input_resize: bicubic   # bicubic | bilinear | area
  head_dim: 16            # 32 = research code
  # How the refiner reads its inputs and starts (vimd.models.refiner docstring). Defaults: the
  # residual recipe that starts from GA x scaffold; the paper's choice is the first of each
  # list (`model=vimd_paper` sets them all). The accuracy benchmark measured each.
  scaffold_encoding: log      # minmax | log
  depth_encoding: log_mean    # fixed | log_mean
  init_base: scaffold         # ga | scaffold
  init_scale: exp             # relu | exp
  output_upsample: scale      # depth | scale
  cost_hypotheses: [0.9, 1.0, 1.1]  # inverse-depth factors of the cost ([1.0]: the paper's one)
  cost_validity: true         # append the fraction of valid warps to the cost
  knot_inputs: true           # knot density + mean knot log ratio as context inputs
  context_image: false        # the target image (grey) as a context input
  # + a 3x3 patch cost at the working resolution per hypothesis (working size a multiple of
  # 4): at 128x160 and a 0.10 m baseline the stride-4 features cannot resolve a 10 % error.
  image_cost: true
  feature_cost: true          # the stride-4 feature cost (false: patch cost only, no ResNet)

loss:
  _target_: vimd.models.losses.DepthLoss
  kind: laplace           # l1 | laplace | gaussian | l1_sequence
  gamma: 0.85
  supervision: full       # full | low
  min_depth: 0.1
  max_depth: 5.0
  eps: 1.0e-3
  lowres_gt: min          # min | nearest
  unmasked_mean: null     # null: true only for l1_sequence
  missing_log_var: l1     # l1 (warn and fall back) | error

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
