# @package _global_
# TartanAir v1 (Wang et al. 2020) as distributed, plus the `vimd-prepare tartanair` output:
# `data=tartanair data.root=/data/tartanair data.prepared_root=/data/tartanair_vimd`.
# The loader options every dataset shares are in shared/datamodule.yaml; the ones set below
# override them.
defaults:
  - shared/datamodule
  - _self_

data:
  _target_: vimd.preparation.tartanair.TartanAirDataModule
  # Folder with <env>/<Easy|Hard>/P00N/ trajectories.
  root: ${paths.data_dir}/tartanair
  # Output of `vimd-prepare tartanair` (imu.txt, sparse_depth/, pose_vio.txt per trajectory).
  prepared_root: ${paths.data_dir}/tartanair_vimd
  # Deterministic 70/30 split per difficulty, or explicit id lists (env/Easy/P000).
  train_fraction: 0.7
  split_seed: 0
  train_trajectories: null
  test_trajectories: null
  environments: null
  # fx fy cx cy at 480x640 (scaled proportionally for other image sizes).
  intrinsics: [320.0, 320.0, 320.0, 240.0]
  # TartanAir has no timestamps: frame i is at i / fps.
  fps: 10.0
  # Use ground-truth instead of VIO poses for T_ref_tgt.
  use_gt_poses: false
  # Sparse depth + poses of the preparation: simulated (VIO error/drift models) or gtsam
  # (vimd.vio on the images + simulated IMU; `vimd-prepare tartanair --vio gtsam`).
  vio: simulated
  # Run the preparation in prepare_data for unprepared trajectories (slow on the full set).
  auto_prepare: false
  prepare:
    imu_rate: 200.0
    n_points: 150
    seed: 0
  # Input resolution: null = the native 480x640 (shared/datamodule.yaml).
  # Skip targets whose references are farther than this (the VIMD research code's limits).
  max_translation: 0.8
  max_rotation_deg: 12.0
  sparse_min_depth: 0.1
  # The VIMD research code used 0.1-5 m on TartanAir; sky (huge/non-finite) is masked.
  gt_min_depth: 0.1
optim:
  lr: 1.0e-5
