# A few batches on the CPU with anomaly detection: find crashes and NaNs fast.
defaults:
  - default

accelerator: cpu
devices: 1
max_epochs: 1
limit_train_batches: 2
limit_val_batches: 2
limit_test_batches: 2
num_sanity_val_steps: 0
log_every_n_steps: 1
detect_anomaly: true
