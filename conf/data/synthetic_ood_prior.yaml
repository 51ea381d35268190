# @package _global_
# Out-of-distribution test world: a monocular-prior error that data=synthetic_large never uses
# (a strong fine-lattice scale field, 16-24 cells across, plus a planar tilt 1.5-2x stronger
# than training's largest), everything else drawn from the training ranges, other seeds.
# For evaluation only: the test split has 8 sequences x 24 frames (192 frames); the 2 training
# sequences only keep it a valid DataModule.
defaults:
  - synthetic
  - _self_

data:
  density: 500
  generation:
    seed: 2000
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
      prior_families: [detail_field, tilt]
      prior_family_prob: 1.0
      detail_field_std: [0.3, 0.4]
      detail_grid: [16, 24]
      tilt: [0.45, 0.6]
  min_translation: 0.10  # as synthetic_large
  sparse_max_depth: 10.0
  gt_max_depth: 10.0
