# @package _global_
# The synthetic visual-inertial world (default dataset): generated on first use in VOID layout
# into paths.cache_dir by vimd.synthetic.writers.write_void, then read by the VOID loader.
# All options of vimd.data.base.VimdDataModule are listed; see its docstring for details.
data:
  _target_: vimd.data.void.SyntheticDataModule
  # Generated trees live in <root>/<hash of generation>/void_release (regenerated on change).
  root: ${paths.cache_dir}/synthetic
  # Which generated density to read (must be listed in generation.densities).
  density: 150
  # Keyword arguments of vimd.synthetic.writers.write_void (any world option may be added).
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
  # Input resolution (null = the generated 240x320); K is rescaled, depth resized with nearest.
  height: null
  width: null
  # Centred crop before resizing (null = none); K's principal point follows.
  crop_height: null
  crop_width: null
  batch_size: 4
  num_workers: 0
  persistent_workers: false
  pin_memory: false
  # Reference offsets in the keyframe index and its motion threshold (metres).
  references: [-1, 1]
  # 0.05 m (VOID: 0.10): the short demo sequences then keep most frames as keyframes.
  min_translation: 0.05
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
  sparse_min_depth: 0.2
  sparse_max_depth: 5.0
  gt_min_depth: 0.2
  gt_max_depth: 5.0
  sparse_outlier_m: null
  # auto: load relative_depth/<ts>.npy when it exists; true: required; false: never.
  load_relative_depth: auto
  # Folder mirroring void_release's relative paths with relative_depth/<ts>.npy (null: in place).
  relative_depth_root: null
  # error: bad frames raise with the file named; skip: replaced by the next, counted, logged.
  on_invalid: error
  # Validation: `sequence` (hold out whole train sequences), `frames`, `test` or `none`.
  val_split: sequence
  val_fraction: 0.1
  seed: 0
# The paper's VOID rate; the demo (conf/experiment/synthetic.yaml) trains 10x faster.
optim:
  lr: 1.0e-4
