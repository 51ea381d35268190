# @package _global_
# The accuracy benchmark's training recipe (benchmarks/bench_accuracy.py), sized for a 2-core
# CPU: the large randomised synthetic world at a 128x160 working size.
#   python train.py experiment=synthetic_benchmark                 # VIMD
#   python train.py experiment=synthetic_benchmark model=sml       # the SML baseline
#   python train.py experiment=synthetic_benchmark data=void data.root=<VOID-layout set>
# The benchmark caps each training with trainer.max_time (its --budget-min).
defaults:
  - override /data: synthetic_large

task_name: synthetic_benchmark
tags: [benchmark]
optim:
  # Measured at 1e-3 (README, "Accuracy on unseen worlds"): the GRU iterations then drifted
  # 14 % above the GA x robust-scaffold start in-distribution; at 1e-4 the no-GRU recipe kept
  # it (harness run C). The benchmark has not been re-run at 1e-4.
  lr: 1.0e-4
trainer:
  max_epochs: 6
  num_sanity_val_steps: 0
  log_every_n_steps: 10
model:
  scheduler:
    step_size: 3
    gamma: 0.5
  net:
    # 240x320 frames: half resolution for the networks (multiples of 32 for the SML encoder).
    working_hw: [128, 160]
