# Global alignment only (no parameters, no training): `python eval.py model=ga`.
defaults:
  - backbone: precomputed
  - shared/depth_module@_here_
  - _self_

method_name: ga

net:
  _target_: vimd.models.ga.GlobalAlignmentModel
  min_depth: ${..min_depth}
  max_depth: ${..max_depth}
  working_hw: [288, 384]
