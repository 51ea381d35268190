# @package _global_
# The demo's sizing (`python train.py` = `make demo`), for the embedded synthetic world on a
# 2-core CPU. conf/train.yaml picks the experiment named like the dataset, so this applies to
# `data=synthetic` only; `experiment=demo` selects it together with the data.
optim:
  # The refiner starts at GA x scaffold: the VOID rate keeps that gain (1e-3 drifted away from
  # it on held-out worlds, docs/decisions.md).
  lr: 1.0e-4
trainer:
  max_epochs: 4
  num_sanity_val_steps: 0
  log_every_n_steps: 5
model:
  net:
    # 240x320 frames: half resolution for the networks (multiples of 32 for the SML encoder;
    # K is scaled per axis); supervision stays at the native 240x320.
    working_hw: [128, 160]
