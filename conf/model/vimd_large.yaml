# The full-size VIMD refiner with the residual recipe's inputs and start: the ResNet-18 feature
# cost and the patch cost, a 128-channel update, the Laplace loss. The default refiner before
# the benchmarked one (`model=vimd`) replaced it; it needs a GPU to train in reasonable time.
defaults:
  - backbone: precomputed
  # null | correspondence (conf/model/feature_loss/): an extra training loss on the encoder.
  - feature_loss: null
  - shared/depth_module@_here_
  - _self_

method_name: vimd
iterations: 3
uncertainty: true

# Drop knots whose log ratio is 0.25 (28 %) off their 8 neighbours' median.
aligner:
  outlier_threshold: 0.25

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
    depth: log_mean
    scaffold: log
    knots: true
    ga_mean: 0.729
    ga_std: 0.210
    scaffold_mean: 0.404
    scaffold_std: 0.117
    resize: bicubic
  init:
    base: scaffold
    scale: exp
    upsample: scale
  cost:
    hypotheses: [0.9, 1.0, 1.1]
    validity: true
    invalid: zero
    contrast: false
    vertex: false
    features:
      dim: 64
      model: resnet18
      # Local ImageNet weights of the trunk (e.g. ${paths.weights_dir}/resnet18.a1_in1k.safetensors);
      # null = random init. Nothing is downloaded.
      pretrained_path: null
    patches:
      step: 1
      pose_alignment: null
  layout:
    channels_last: true
    upsample_intermediate: false

loss:
  kind: laplace
