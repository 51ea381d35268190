# Force the CPU (laptops, CI).
defaults:
  - default

# A full run: every batch, the paper's 25 epochs, a sanity check before training.
max_epochs: 25
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 2
log_every_n_steps: 50
accelerator: cpu
devices: 1
