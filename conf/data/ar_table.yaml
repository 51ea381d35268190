# @package _global_
# AR Table (Chen et al. 2023): ROS1 bags + ground-truth trajectories, extracted once into
# paths.cache_dir (keyed by bag content and options). Evaluation only, as in the paper:
# `python eval.py data=ar_table data.root=/data/ar_table ckpt_path=...`.
# The loader options every dataset shares are in shared/datamodule.yaml; the ones set below
# override them.
defaults:
  - shared/datamodule
  - _self_

data:
  _target_: vimd.preparation.ar_table.ARTableDataModule
  # Folder with <sequence>.bag and <sequence>_groundtruth.txt (patterns below).
  root: ${paths.data_dir}/ar_table
  cache_root: ${paths.cache_dir}/ar_table
  # Test sequences (null: every *.bag in root); train_sequences for fitting (paper: none).
  sequences: null
  train_sequences: []
  bag_pattern: "{sequence}.bag"
  gt_pattern: "{sequence}_groundtruth.txt"
  gt_root: null
  color_topic: /d455/color/image_raw
  # Ground truth must be registered to the colour camera (same pixels). auto: the bag's
  # /d455/aligned_depth_to_color/image_raw, else /d455/depth/image_rect_raw (the depth camera's
  # own image), which is refused unless the depth camera is calibrated below (then registered
  # by z-buffered reprojection, holes left invalid).
  depth_topic: auto
  imu_topic: /d455/imu
  # null: a topic is registered when its name says "aligned"; true/false: say so explicitly.
  depth_registered: null
  # Depth camera fx fy cx cy at depth_calibration_hw (null: calibration_hw) and T_color_depth
  # (the depth camera in the colour camera frame, m / quaternion xyzw), for unregistered depth.
  depth_intrinsics: null
  depth_calibration_hw: null
  depth_to_color_translation: null
  depth_to_color_rotation_xyzw: [0.0, 0.0, 0.0, 1.0]
  # Colour camera (Kalibr): fx fy cx cy at calibration_hw, scaled to the image size.
  intrinsics: [416.852, 414.921, 421.025, 237.762]
  calibration_hw: [480, 848]
  # T_cam_imu: identity rotation, IMU at this translation in the colour camera frame (m).
  cam_imu_translation: [-0.0275, -0.0031, -0.0236]
  cam_imu_rotation_xyzw: [0.0, 0.0, 0.0, 1.0]
  # t_imu = t_cam + time_shift (Kalibr timeshift_cam_imu, s).
  time_shift: 0.002524
  # Colour frames take the nearest depth within this many seconds (else dropped, counted).
  depth_tolerance: 0.02
  gt_tolerance: 0.005
  # Evaluation window after the first colour frame (paper: one minute; null = whole bag).
  window_start_s: 0.0
  window_s: 60.0
  # Sparse depth: simulated (tracked corners + VIO error model) or openvins (loop_depth/).
  sparse_source: simulated
  # Poses for T_ref_tgt: gt, simulated (GT + drift) or openvins (traj_estimate.txt).
  pose_source: simulated
  # <openvins_dir>/<sequence>/{loop_depth/,traj_estimate.txt} for the openvins sources.
  openvins_dir: null
  # gtsam: both sources from vimd.vio (GTSAM VIO on the bag's colour frames + IMU, with the
  # calibration above); null: sparse_source / pose_source as set. vio_options: vimd.vio.config.
  vio: null
  vio_options: {}
  n_points: 150
  error_model: {}
  drift_model: {}
  extract_seed: 0
  # Input resolution: null = the native 480x848 (shared/datamodule.yaml).
  batch_size: 4
  num_workers: 2
  persistent_workers: false
  # Evaluation only: no training augmentation.
  augmentation:
    enabled: false
  # The paper removed sparse points more than 8 cm off the ground truth.
  sparse_outlier_m: 0.08
  # Validate on the test sequences (there is no training split by default).
  val_split: test
optim:
  lr: 1.0e-5
