# @package _global_
# The full model without GRU refinement (iterations 0).
# Sets only keys that every model config (vimd, sml, ga) has; sml/ga ignore iterations and
# uncertainty, and a likelihood loss on a model without log-variance falls back to L1 (warning).
model:
  iterations: 0
  uncertainty: true
  loss:
    kind: laplace
    supervision: full
    # The paper's rows compare depth (model=vimd's own loss is on log depth).
    space: depth
