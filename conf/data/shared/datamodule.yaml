# @package _global_
# The options of vimd.data.datamodule.VimdDataModule that every dataset shares (see its
# docstring), with VOID's values. Each conf/data/<dataset>.yaml lists this file first in its
# defaults and sets its own keys, and overrides any of these, after it (_self_ last).
data:
  # Input resolution (null = the dataset's native size); K is rescaled, depth resized with
  # nearest.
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
  # Valid depth ranges (m) of the sparse points and of the ground truth (VOID's evaluation).
  sparse_min_depth: 0.2
  sparse_max_depth: 5.0
  gt_min_depth: 0.2
  gt_max_depth: 5.0
  # Drop sparse points more than this far (m) from the ground truth (null = off).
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
