# @package _global_
# The full model without uncertainty head, trained with L1.
# Sets only keys that every model config (vimd, sml, ga) has; sml/ga ignore iterations and
# uncertainty, and a likelihood loss on a model without log-variance falls back to L1 (warning).
model:
  iterations: 3
  uncertainty: false
  loss:
    kind: l1
    supervision: full
    # The paper's rows compare depth (model=vimd's own loss is on log depth).
    space: depth
