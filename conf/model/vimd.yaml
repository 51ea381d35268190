# The VIMD refiner, the residual recipe (`model=vimd_paper`: the paper's choices): `python train.py`.
defaults:
  - backbone: precomputed
  # null | correspondence (conf/model/feature_loss/): an extra training loss on the encoder.
  - feature_loss: null
  - shared/depth_module@_here_
  - _self_

method_name: vimd
iterations: 3
uncertainty: true

# The residual recipe drops knots whose log ratio is 0.25 (28 %) off their 8 neighbours' median.
aligner:
  outlier_threshold: 0.25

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
  context_width: 48       # channels of the context encoder's stride-2 stage (x2 at stride 4)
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
  cost_invalid: zero          # zero | neutral | consistent: the cost of an invalid warp (refiner docstring)
  cost_parallax: false        # + the pixels a 10 % inverse-depth change moves each match
  cost_contrast: false        # costs as [level, differences]: the update wakes early (report 12-22 s7)
  # + each cost's parabola-vertex step and curvature (refiner docstring); with cost_contrast on
  # two seeds -7.3 / -4.5 / +4.8 % (docs/accuracy_benchmark_2026-12-24.md, section 1): off
  cost_vertex: false
  knot_inputs: true           # knot density + mean knot log ratio as context inputs
  context_image: false        # the target image (grey) as a context input
  # + a 3x3 patch cost at the working resolution per hypothesis (working size a multiple of
  # 4): at 128x160 and a 0.10 m baseline the stride-4 features cannot resolve a 10 % error.
  image_cost: true
  feature_cost: true          # the stride-4 feature cost (false: patch cost only, no ResNet)
  patch_grid: reference       # reference | target: the grid the cost's 3x3 patches are taken in
  patch_step: 1               # 2: the patch cost at every 2nd pixel of a cell (a quarter of the warps)
  # Gauss-Newton steps aligning each reference to the target photometrically with the initial
  # depth before the iterations (0: VIO poses as given; needs image_cost). The prior is the
  # VIO error per axis (vimd.ops.pose_refinement). On in model=vimd_fast, where it was
  # measured (docs/accuracy_benchmark_2026-12-22.md, section 4).
  pose_refinement: 0
  pose_realign: false       # align again before every later iteration, with its depth
  pose_prior_rotation_deg: 0.25
  pose_prior_translation_m: 0.005

loss:
  kind: laplace
