# @package _global_
# TartanAir v1 (Wang et al. 2020) as distributed, plus the `vimd-prepare tartanair` output:
# `data=tartanair data.root=/data/tartanair data.prepared_root=/data/tartanair_vimd`.
# All options of vimd.data.base.VimdDataModule are listed; see its docstring for details.
data:
  _target_: vimd.data.tartanair.TartanAirDataModule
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
  # Input resolution (null = native 480x640); K is rescaled, depth resized with nearest.
  height: null
  width: null
  # Centred crop before resizing (null = none); K's principal point follows.
  crop_height: null
  crop_width: null
  batch_size: 8
  num_workers: 4
  persistent_workers: true
  pin_memory: false
  # Reference offsets in the keyframe index and its motion threshold (metres).
  references: [-1, 1]
  min_translation: 0.10
  # Skip targets whose references are farther than this (null = off).
  max_translation: 0.8
  max_rotation_deg: 12.0
  # keyframes: filtered index (training); all: every listed frame (VI-Depth evaluation).
  train_targets: keyframes
  eval_targets: all
  reference_fallback: true
  # Percent of valid sparse points dropped, seeded per sample (paper: 10/50/80).
  reduction: 0.0
  reduction_seed: 0
  # Test-time reference-pose noise (also `datamodule.set_pose_noise(t, r)`).
  pose_noise_translation: 0.0
  pose_noise_rotation_deg: 0.0
  augmentation:
    enabled: true
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    gamma: 0.1
    # Geometry-consistent flip (K cx' = W-1-cx, poses mirror-conjugated).
    hflip_prob: 0.5
    # Reference-pose perturbation (off, as in the paper); when on, up to this translation (m) /
    # rotation (deg): the size of real VIO relative-pose error between keyframes.
    pose_noise: false
    pose_translation: 0.01
    pose_rotation_deg: 0.3
  sparse_min_depth: 0.1
  sparse_max_depth: 5.0
  # The VIMD research code used 0.1-5 m on TartanAir; sky (huge/non-finite) is masked.
  gt_min_depth: 0.1
  gt_max_depth: 5.0
  sparse_outlier_m: null
  # auto: load relative_depth/<ts>.npy when it exists; true: required; false: never.
  load_relative_depth: auto
  # Folder mirroring the dataset's relative paths with relative_depth/<ts>.npy (null: in place).
  relative_depth_root: null
  # error: bad frames raise with the file named; skip: replaced by the next, counted, logged.
  on_invalid: error
  # Validation: `sequence` (hold out whole train sequences), `frames`, `test` or `none`.
  val_split: sequence
  val_fraction: 0.1
  seed: 0
optim:
  lr: 1.0e-5
