# GA x raw scale scaffold (no parameters, no training): `python eval.py model=scaffold`, the bar
# every learned model must clear. Robust variant: `model.aligner.outlier_threshold=0.25`.
defaults:
  - backbone: precomputed
  - shared/depth_module@_here_
  - _self_

method_name: scaffold

net:
  _target_: vimd.models.ga_scaffold.ScaffoldModel
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  working_hw: [288, 384]
