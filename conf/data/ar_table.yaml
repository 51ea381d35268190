# @package _global_
# AR Table (Chen et al. 2023): ROS1 bags + ground-truth trajectories, extracted once into
# paths.cache_dir (keyed by bag content and options). Evaluation only, as in the paper:
# `python eval.py data=ar_table data.root=/data/ar_table ckpt_path=...`.
data:
  _target_: vimd.data.ar_table.ARTableDataModule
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
  # Input resolution (null = native 480x848); K is rescaled, depth resized with nearest.
  height: null
  width: null
  # Centred crop before resizing (null = none); K's principal point follows.
  crop_height: null
  crop_width: null
  batch_size: 4
  num_workers: 2
  persistent_workers: false
  pin_memory: false
  # Reference offsets in the keyframe index and its motion threshold (metres).
  references: [-1, 1]
  min_translation: 0.10
  # Skip targets whose references are farther than this (null = off).
  max_translation: null
  max_rotation_deg: null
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
    enabled: false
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
  sparse_min_depth: 0.2
  sparse_max_depth: 5.0
  gt_min_depth: 0.2
  gt_max_depth: 5.0
  # The paper removed sparse points more than 8 cm off the ground truth.
  sparse_outlier_m: 0.08
  # auto: load relative_depth/<ts>.npy when it exists; true: required; false: never.
  load_relative_depth: auto
  # Folder mirroring the dataset's relative paths with relative_depth/<ts>.npy (null: in place).
  relative_depth_root: null
  # error: bad frames raise with the file named; skip: replaced by the next, counted, logged.
  on_invalid: error
  # Validation: `sequence` (hold out whole train sequences), `frames`, `test` or `none`.
  val_split: test
  val_fraction: 0.1
  seed: 0
optim:
  lr: 1.0e-5
