# VI-Depth's ScaleMapLearner retrained in our framework: `python train.py model=sml`.
# SML has no iterations or uncertainty head (a likelihood loss then falls back to L1 with a
# warning, see vimd.models.losses).
defaults:
  - backbone: precomputed
  - shared/depth_module@_here_
  - _self_

method_name: sml

net:
  _target_: vimd.models.sml.SMLModel
  depth_predictor: dpt_hybrid   # selects the input-normalisation constants (docs/sml.md Sec. 7)
  density: 150
  min_pred: ${..min_depth}
  max_pred: ${..max_depth}
  working_hw: [288, 384]
  # Official VI-Depth checkpoint (local file, loaded strictly) or null to train from scratch.
  checkpoint: null
  # Local ImageNet weights of the EfficientNet-Lite3 encoder (used when checkpoint is null).
  pretrained_encoder: null
  norm_stats: null
  allow_pickle: false
