# @package _global_
# The accuracy benchmark's training recipe (benchmarks/bench_accuracy.py), sized for a 2-core
# CPU: the large randomised synthetic world (0.10 m keyframes) at a 128x160 working size,
# 1,300 steps with a cosine learning rate. Why each choice: docs/decisions.md.
#   python train.py experiment=synthetic_benchmark                 # VIMD (model=vimd)
#   python train.py experiment=synthetic_benchmark model=sml       # the SML baseline
#   python train.py experiment=synthetic_benchmark model=vimd_large  # the full-size refiner
#   python train.py experiment=synthetic_benchmark data=void data.root=<VOID-layout set>
# The benchmark also caps each training with trainer.max_time (its --budget-min) and trains
# one model at a time with both cores.
defaults:
  - override /data: synthetic_large
  - override /model: vimd
  # Per-step cosine from optim.lr to 5 % of it over trainer.max_steps: the seeds agree better
  # than with a constant rate, and the initial head no longer drifts above its start.
  # `model/scheduler=step` restores the per-epoch StepLR.
  - override /model/scheduler: cosine

task_name: synthetic_benchmark
tags: [benchmark]
optim:
  # 1e-3 let the GRU drift above its GA x robust-scaffold start; 1e-4 learned nothing in a CPU
  # budget.
  lr: 3.0e-4
trainer:
  # As many steps as fit the benchmark's CPU budget.
  max_steps: 1300
  max_epochs: 40
  num_sanity_val_steps: 0
  log_every_n_steps: 10
  # An epoch of the large world (920 batches) is longer than the CPU budget reaches: validate
  # four times per epoch, so the best checkpoint is chosen on held-out sequences.
  val_check_interval: 0.25
model:
  # Every model the benchmark compares (SML, the full-size refiner) is trained the way
  # conf/model/vimd.yaml trains VIMD: L1 on log depth without a log-variance head, exact
  # reference poses in half of the training steps where the data has them.
  uncertainty: false
  loss:
    kind: l1
    space: log
  training_poses: auto
  training_gt_fraction: 0.5
  net:
    # 240x320 frames: half resolution for the networks (multiples of 32 for the SML encoder).
    working_hw: [128, 160]
