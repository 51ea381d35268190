# @package _global_
# The full model supervised at the working (low) resolution.
# Sets only keys that every model config (vimd, sml, ga) has; sml/ga ignore iterations and
# uncertainty, and a likelihood loss on a model without log-variance falls back to L1 (warning).
model:
  iterations: 3
  uncertainty: true
  loss:
    kind: laplace
    supervision: low
    # The paper's rows compare depth (model=vimd's own loss is on log depth).
    space: depth
