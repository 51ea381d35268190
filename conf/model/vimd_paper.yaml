# The refiner exactly as the paper describes it (Sec. "Iterative Refinement"): min-max
# normalised scaffold and VOID-statistics depth normalisation as inputs, the initial scale
# ReLU(1 + x) around GA, the cosine cost of ResNet-18 stride-4 features at the current depth,
# bicubic upsampling of the inverse depth, every sparse point kept, the Laplace loss.
# `python train.py model=vimd_paper`.
defaults:
  - backbone: precomputed
  # null | correspondence (conf/model/feature_loss/): an extra training loss on the encoder.
  - feature_loss: null
  - shared/depth_module@_here_
  - _self_

method_name: vimd
iterations: 3
uncertainty: true

aligner:
  method: ls
  outlier_threshold: null

net:
  _target_: vimd.models.refiner.VIMDRefiner
  working_hw: [288, 384]
  iterations: ${..iterations}
  num_refs: 2
  detach: true
  uncertainty: ${..uncertainty}
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  widths:
    hidden: 128
    context: 32         # 64 = research code
    projection: 32      # 128 = research code
    head: 16            # 32 = research code
    context_stage: 48
    context_norm: batch
  inputs:
    depth: fixed
    scaffold: minmax
    knots: false
    ga_mean: 0.729
    ga_std: 0.210
    scaffold_mean: 0.404
    scaffold_std: 0.117
    resize: bicubic
  init:
    base: ga
    scale: relu
    upsample: depth
  cost:
    hypotheses: [1.0]
    validity: false
    invalid: zero
    contrast: false
    vertex: false
    features:
      dim: 64
      model: resnet18
      # Local ImageNet weights of the trunk (e.g. ${paths.weights_dir}/resnet18.a1_in1k.safetensors);
      # null = random init. Nothing is downloaded.
      pretrained_path: null
    patches: null
  layout:
    channels_last: true
    upsample_intermediate: false

loss:
  kind: laplace
