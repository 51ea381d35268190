# @package _global_
# The demo's sizing (`python train.py` = `make demo`), for the embedded synthetic world on a
# 2-core CPU. conf/train.yaml picks the experiment named like the dataset, so this applies to
# `data=synthetic` only; `experiment=demo` selects it together with the data.
optim:
  # A short run: 10x the VOID rate (1e-4); the StepLR schedule halves it every 8 epochs.
  lr: 1.0e-3
trainer:
  max_epochs: 4
  num_sanity_val_steps: 0
  log_every_n_steps: 5
model:
  net:
    # 240x320 frames: half resolution for the networks (multiples of 32 for the SML encoder;
    # K is scaled per axis); supervision stays at the native 240x320.
    working_hw: [128, 160]
