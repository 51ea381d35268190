# The refiner exactly as the paper describes it (Sec. "Iterative Refinement"): min-max
# normalised scaffold and VOID-statistics depth normalisation as inputs, the initial scale
# ReLU(1 + x) around GA, bicubic upsampling of the inverse depth, one cost at the current depth,
# every sparse point kept. `python train.py model=vimd_paper` (the ablation rows of the
# accuracy benchmark compare it with model=vimd).
defaults:
  - vimd
  - _self_

method_name: vimd
aligner:
  method: ls
  outlier_threshold: null
net:
  scaffold_encoding: minmax
  depth_encoding: fixed
  init_base: ga
  init_scale: relu
  output_upsample: depth
  cost_hypotheses: [1.0]
  cost_validity: false
  knot_inputs: false
  context_image: false
  image_cost: false
