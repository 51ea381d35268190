# The fast refiner (issue 14): model=vimd_cpu with a 32-channel GRU and the patch cost at every
# second pixel of a feature cell.
# After the cost fix (vimd.models.cost_volume.cosine_similarity) the update block is the
# largest part of the refiner that a config can shrink without touching the paper's structure:
# its separable convolutions are ~4x cheaper at 32 channels than at 64; the context encoder and
# the full-resolution head (convolutions at the working and native size) keep their widths.
# Measured in benchmarks/bench_models.py against SML (README, "Speed"); its accuracy on the
# accuracy benchmark's worlds is in docs/accuracy_benchmark_2026-12-20.md and -22.md.
defaults:
  - vimd_cpu
  - _self_

net:
  hidden_dim: 32
  # model.net.cost_parallax=true (the pixels a 10 % inverse-depth change moves each match, as
  # an update input) was measured on two seeds and is not on: 3 it iMAE 36.52 / 78.42 / 36.83
  # (seed 42) and 41.42 / 80.01 / 42.21 (seed 7) against 37.20 / 78.01 / 38.07 and 38.05 /
  # 79.50 / 38.09 without (docs/accuracy_benchmark_2026-12-22.md, section 3).
  # The VIO poses aligned photometrically to the target with the initial depth (5 Gauss-Newton
  # steps, priors 0.25 deg / 5 mm per axis) before the iterations use them: 3 it iMAE 37.15 /
  # 75.24 / 33.32 (seed 42) and 37.30 / 77.88 / 34.70 (seed 7) against 37.11 / 78.61 / 38.15
  # and 38.05 / 79.50 / 38.09 without (docs/accuracy_benchmark_2026-12-22.md, section 4).
  # model.net.pose_refinement=0 gives the VIO poses as they are.
  pose_refinement: 5
  # The update reads each cost as its level and the other hypotheses' differences from it
  # (cost_contrast) and the Newton step to its parabola's vertex with its curvature
  # (cost_vertex), over the references that see the pixel at every hypothesis
  # (cost_invalid=consistent: a hypothesis whose warp leaves a reference no longer sheds that
  # reference's cost and looks better, which pushed near wide-angle surfaces towards the
  # camera). 3 it iMAE large / ood_prior / ood_noise 33.08 / 70.19 / 31.68 (seed 42) and
  # 34.44 / 73.75 / 34.87 (seed 7) against 36.11 / 73.75 / 32.77 and 37.32 / 77.49 / 34.68
  # without the three (two-seed means -8.1 / -4.8 / -1.3 %); contrast + vertex alone lost
  # +4.8 % on ood_noise (docs/accuracy_benchmark_2026-12-24.md, section 5).
  # model.net.cost_contrast=false model.net.cost_vertex=false model.net.cost_invalid=zero
  # restores the costs as computed.
  cost_contrast: true
  cost_vertex: true
  cost_invalid: consistent
  # The patch cost at every second pixel of each 4x4 feature cell in each direction (whose four
  # 3x3 patches still cover the cell): a quarter of the warps and cosines, the cost was 38 % of
  # the forward at 288x384. 3 it iMAE large / ood_prior / ood_noise 32.76 / 69.23 / 30.45
  # (seed 42) and 33.97 / 74.14 / 32.42 (seed 7) against 32.22 / 68.54 / 30.48 and 33.20 /
  # 73.04 / 32.20 at every pixel (two-seed means +2.0 / +1.3 / +0.3 %, within issue 14's 3 %);
  # with model.net.context_width=32 as well +3.6 / +3.5 / +3.1 %, so the context keeps its 48
  # (docs/accuracy_benchmark_2026-12-24.md, section 13). model.net.patch_step=1: every pixel.
  patch_step: 2
