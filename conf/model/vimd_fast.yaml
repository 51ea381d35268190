# The fast refiner (issue 14): model=vimd_cpu with a 32-channel GRU, the hidden size being what
# dominates the refiner's time at the VOID working size (the update block's separable
# convolutions are ~4x cheaper at 32 channels than at 64). Measured in
# benchmarks/bench_models.py against SML; its accuracy on the accuracy benchmark's worlds is in
# docs/accuracy_benchmark_2026-12-17.md, section 5.
defaults:
  - vimd_cpu
  - _self_

net:
  hidden_dim: 32
