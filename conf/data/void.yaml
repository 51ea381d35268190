# @package _global_
# VOID release (Wong et al. 2020) read as distributed: `data=void data.root=/data/void_release`.
# The loader options every dataset shares (and their VOID values) are in shared/datamodule.yaml.
defaults:
  - shared/datamodule
  - _self_

data:
  _target_: vimd.preparation.void.VoidDataModule
  # The void_release folder (containing void_150/, void_500/, void_1500/).
  root: ${paths.data_dir}/void_release
  # Sparse points per frame: 150, 500 or 1500.
  density: 150
  # Sparse points and poses: dataset (the tree's own sparse_depth/, validity_map/,
  # absolute_pose/) or gtsam (vimd.vio run once per sequence on its image/ + imu.txt +
  # calibration.json; the VOID release has no IMU, so this needs a VOID-like tree with one).
  vio: dataset
  vio_root: ${paths.cache_dir}/vio/void
  # vimd.vio.config options, e.g. {backend: {window: 15}}.
  vio_options: {}
optim:
  lr: 1.0e-4
