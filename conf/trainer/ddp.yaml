# Multi-GPU data parallel (the paper trained on 2 GPUs with a global batch of 8: with
# `data.batch_size` per process, use data.batch_size=4 on 2 GPUs for a global batch of 8).
defaults:
  - default

# A full run: every batch, the paper's 25 epochs, a sanity check before training.
max_epochs: 25
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 2
log_every_n_steps: 50
strategy: ddp
accelerator: gpu
devices: 2
num_nodes: 1
sync_batchnorm: true
use_distributed_sampler: true
