# One GPU. Mixed precision is an option: `trainer.precision=16-mixed`.
defaults:
  - default

# A full run: every batch, the paper's 25 epochs, a sanity check before training.
max_epochs: 25
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 2
log_every_n_steps: 50
accelerator: gpu
devices: 1
benchmark: true
