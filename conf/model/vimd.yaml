# The VIMD refiner as the accuracy benchmark trains and reports it (`python train.py`,
# `experiment=synthetic_benchmark`): the paper's iterative refiner with a residual start, a
# patch cost in place of the ResNet-18 feature cost and a 32-channel update, sized so that it
# trains on a CPU. Why each choice: docs/decisions.md. `model=vimd_paper` is the paper's
# refiner, `model=vimd_large` the full-size one.
defaults:
  - backbone: precomputed
  # null | correspondence (conf/model/feature_loss/): an extra training loss on the encoder.
  - feature_loss: null
  - shared/depth_module@_here_
  - _self_

method_name: vimd
iterations: 3
# L1 on log depth without a log-variance head: with the Laplace NLL the loss fell through the
# variance head while the depth drifted. `uncertainty=true loss.kind=laplace`: the paper's.
uncertainty: false
# Exact reference poses in half of the training steps where the data has them (VIO poses in
# the others, and at validation and test): the update learns on geometry where the cost is
# informative, and that the poses it meets later are not exact.
training_poses: auto
training_gt_fraction: 0.5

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
    hidden: 32          # the update's separable convolutions are ~4x cheaper than at 64
    context: 32
    projection: 32
    head: 16
    context_stage: 48   # 32 lost accuracy on every world
    context_norm: batch
  inputs:
    depth: log_mean     # log(Z / geometric mean): independent of the scene's depth range
    scaffold: log       # keeps the size of the correction the sparse points ask for
    knots: true         # where the scaffold is measured and where only interpolated
    ga_mean: 0.729
    ga_std: 0.210
    scaffold_mean: 0.404
    scaffold_std: 0.117
    resize: bicubic
  init:
    base: scaffold      # start from GA x scaffold, the no-learning baseline: learn the residual
    scale: exp
    upsample: scale     # keep the prior's full-resolution edges
  cost:
    hypotheses: [0.9, 1.0, 1.1]
    validity: true
    # Over the references that see a pixel at every hypothesis: a hypothesis whose warp
    # leaves a reference no longer looks better for it.
    invalid: consistent
    contrast: true      # the update reads each cost's level and its differences
    vertex: true        # and the Newton step to its parabola's vertex
    # At the benchmark's 128x160 the stride-4 features resolve depth no better than the
    # patches do, and the ResNet-18 trunk was most of a training step.
    features: null
    patches:
      step: 2           # every second pixel of a cell: a quarter of the warps
      # The VIO poses aligned photometrically to the target with the initial depth.
      pose_alignment:
        iterations: 5
        prior_rotation_deg: 0.25
        prior_translation_m: 0.005
  layout:
    channels_last: true
    upsample_intermediate: false

loss:
  kind: l1
  # Relative error: near surfaces, where iMAE is made, weigh ~1/D more.
  space: log
