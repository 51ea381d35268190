# Multi-GPU data parallel (the paper trained on 2 GPUs with a global batch of 8: with
# `data.batch_size` per process, use data.batch_size=4 on 2 GPUs for a global batch of 8);
# everything else as conf/trainer/default.yaml.
defaults:
  - default

strategy: ddp
accelerator: gpu
devices: 2
num_nodes: 1
sync_batchnorm: true
use_distributed_sampler: true
