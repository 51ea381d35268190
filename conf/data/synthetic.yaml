# @package _global_
# The synthetic visual-inertial world (default dataset): generated on first use in VOID layout
# into paths.cache_dir by vimd.synthetic.writers.void.write_void, then read by the VOID loader.
# The loader options every dataset shares are in shared/datamodule.yaml; the ones set below
# override them.
defaults:
  - shared/datamodule
  - _self_

data:
  _target_: vimd.preparation.void.SyntheticDataModule
  # Generated trees live in <root>/<hash of generation>/void_release (regenerated on change).
  root: ${paths.cache_dir}/synthetic
  # Which generated density to read (must be listed in generation.densities).
  density: 150
  # Keyword arguments of vimd.synthetic.writers.void.write_void (any world option may be added).
  generation:
    seed: 0
    n_train_sequences: 4
    n_test_sequences: 2
    n_frames: 24
    height: 240
    width: 320
    densities: [150]
    progress: true
  # Sparse points and poses: dataset (the tree's own sparse_depth/, validity_map/,
  # absolute_pose/) or gtsam (vimd.vio run once per sequence on its image/ + imu.txt +
  # calibration.json; the VOID release has no IMU, so this needs a VOID-like tree with one).
  vio: dataset
  # null: <tree>/void_release/vio_gtsam (next to the generated tree).
  vio_root: null
  # vimd.vio.config options, e.g. {backend: {window: 15}}.
  vio_options: {}
  # Input resolution: null = the generated 240x320 (shared/datamodule.yaml).
  batch_size: 4
  num_workers: 0
  persistent_workers: false
  # 0.05 m (VOID: 0.10): the short demo sequences then keep most frames as keyframes.
  min_translation: 0.05
# The paper's VOID rate; the demo (conf/experiment/synthetic.yaml) trains 10x faster.
optim:
  lr: 1.0e-4
