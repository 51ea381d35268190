# @package _global_
# Tab. IV row 1: no full-res supervision, no GRU refinement, L1.
# Sets only keys that every model config (vimd, sml, ga) has; sml/ga ignore iterations and
# uncertainty, and a likelihood loss on a model without log-variance falls back to L1 (warning).
model:
  iterations: 0
  uncertainty: false
  loss:
    kind: l1
    supervision: low
    # The paper's rows compare depth (model=vimd's own loss is on log depth).
    space: depth
