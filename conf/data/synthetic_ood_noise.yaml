# @package _global_
# Out-of-distribution test world: VIO and camera settings that data=synthetic_large never uses:
# exactly 8 % outliers with factors up to 5x, 500 points in every frame, stronger depth-dependent
# VIO noise (2-5 % relative, doubling by 1-2 m), a field of view of 95-105 deg (training:
# 50-90) and another scene mix (no plain rooms: corridors, halls, cluttered desks). The prior
# errors follow the training ranges; other seeds. For evaluation only: the test split has 8
# sequences x 24 frames (192 frames); the 2 training sequences only keep it a valid DataModule.
defaults:
  - synthetic
  - _self_

data:
  density: 500
  generation:
    seed: 3000
    n_train_sequences: 2
    n_test_sequences: 8
    n_frames: 24
    height: 240
    width: 320
    densities: [500]
    workers: null
    # Generator revision (part of the cache key only): bumped when vimd.synthetic changes
    # what these options produce, so cached trees are regenerated.
    revision: 1
    progress: true
    randomize:
      scene_families: [corridor, hall, cluttered]
      scene_weights: [0.4, 0.4, 0.2]
      hfov_deg: [95.0, 105.0]
      # null: every frame tracks the folder's 500 points.
      density: null
      outlier_fraction: [0.08, 0.08]
      outlier_factor: [1.5, 5.0]
      rel_noise: [0.02, 0.05]
      noise_growth_depth: [1.0, 2.0]
  min_translation: 0.10  # as synthetic_large
  sparse_max_depth: 10.0
  gt_max_depth: 10.0
