# @package _global_
# The accuracy benchmark's training recipe (benchmarks/bench_accuracy.py), sized for a 2-core
# CPU: the large randomised synthetic world (0.10 m keyframes) at a 128x160 working size,
# 1,300 steps with a cosine learning rate (docs/accuracy_benchmark_2026-12-20.md, section 7;
# 1,300 instead of 1,000: docs/accuracy_benchmark_2026-12-24.md, section 8).
#   python train.py experiment=synthetic_benchmark                 # VIMD (model=vimd_fast)
#   python train.py experiment=synthetic_benchmark model=sml       # the SML baseline
#   python train.py experiment=synthetic_benchmark model=vimd      # the full-size refiner
#   python train.py experiment=synthetic_benchmark data=void data.root=<VOID-layout set>
# The benchmark also caps each training with trainer.max_time (its --budget-min, 45 min) and
# trains one model at a time with both cores (bench_train_step.py: 1.87 s per step with two
# threads, 2.11 s with one, 2026-12-22), so 1,300 steps take ~41 min of steps plus five
# validations on that machine. Two trainings side by side on one core each took ~55 min each
# per 1,000 steps there (2.4-3.2 s per step): under the 45-min cap such runs stop early,
# above the cosine's floor.
defaults:
  - override /data: synthetic_large
  # The 32-channel update: with it the iterations read the cost on every seed tried (section
  # 3); model=vimd_cpu (64 channels) was the recipe up to 2026-12-21.
  - override /model: vimd_fast
  # Per-step cosine from optim.lr to 5 % of it over trainer.max_steps: at 1,000 steps it beats
  # 2,000 constant-lr steps in distribution and on ood_noise, the seeds agree within 2.3 %, and
  # the initial head no longer drifts above its parameter-free start (section 7).
  # `model/scheduler=step` restores the per-epoch StepLR.
  - override /model/scheduler: cosine

task_name: synthetic_benchmark
tags: [benchmark]
optim:
  # 1e-3 let the GRU drift above its GA x robust-scaffold start (2026-12-15 report); 1e-4 kept
  # the start but learned nothing in a CPU budget; 3e-4 with the patch cost is this recipe.
  lr: 3.0e-4
trainer:
  # 1,300: two seeds, against 1,000, -3.6 / -2.0 / -7.4 % iMAE (large / ood_prior / ood_noise)
  # and the iterations no longer hurt on ood_noise (3 it / 0 it 0.92 / 0.98 against 0.97 /
  # 1.08); 1,600 would not fit the 45-min budget on the 12-22 machine (section 8).
  max_steps: 1300
  max_epochs: 40
  num_sanity_val_steps: 0
  log_every_n_steps: 10
  # An epoch of the large world (920 batches) is longer than the CPU budget reaches: validate
  # four times per epoch, so the best checkpoint is chosen on held-out sequences.
  val_check_interval: 0.25
model:
  # L1 on depth instead of the Laplace NLL (no log-variance head): with the NLL the loss fell
  # through the variance head while the depth drifted (docs/accuracy_benchmark_2026-12-17.md,
  # section 4: held-out iMAE 46.28 with the NLL, 44.39 with L1, at the same 744 steps).
  # `model.uncertainty=true model.loss.kind=laplace` restores the paper's loss.
  uncertainty: false
  loss:
    kind: l1
    # L1 on log depth (relative error) instead of depth: near surfaces, where iMAE is made,
    # weigh ~1/D more. Seeds 42 / 7, 3 it iMAE large / ood_prior / ood_noise 36.11 / 73.75 /
    # 32.77 and 37.32 / 77.49 / 34.68 against 37.15 / 75.24 / 33.32 and 37.30 / 77.88 / 34.70
    # in depth (two-seed means -1.4 / -1.2 / -0.8 %: within the seeds' spread, never worse);
    # inverse depth (iMAE's own error) left the iterations at their start (45.14 / 84.58 /
    # 35.08; docs/accuracy_benchmark_2026-12-22.md, section 5). SML is trained the same way.
    # `model.loss.space=depth` is the paper's.
    space: log
  # Exact reference poses in training steps where the data has them (the synthetic worlds;
  # VIO poses otherwise), VIO poses at validation and test: the update learns on geometry
  # where the cost is informative (held-out iMAE 44.39 -> 40.84 at 744 steps, section 4).
  training_poses: auto
  # ...in half of the training steps, VIO poses in the other half: the update learns that the
  # poses at test time are not exact, and the iterations hurt least on ood_noise (section 3).
  training_gt_fraction: 0.5
  net:
    # 240x320 frames: half resolution for the networks (multiples of 32 for the SML encoder).
    working_hw: [128, 160]
