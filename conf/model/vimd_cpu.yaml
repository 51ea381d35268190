# The refiner sized for a 2-core CPU training budget (the accuracy benchmark's model,
# `experiment=synthetic_benchmark`): the patch cost alone (no ResNet-18 feature encoder) and a
# 64-channel GRU make a training step 3.6x cheaper than model=vimd (6.1 s -> 1.7 s for batch 4 at
# 128x160, one thread), so a 45-minute budget trains ~4x more steps. At a 128x160 working size
# the stride-4 features resolve depth no better than the raw patches do
# (docs/accuracy_benchmark_2026-12-17.md).
defaults:
  - vimd
  - _self_

net:
  hidden_dim: 64
  feature_cost: false
