# An example SLURM launcher (pip install "vimd[slurm]"):
#   python train.py -m hydra/launcher=slurm_example experiment=paper_ablation ablation=glob(*)
# Each job of the sweep becomes one SLURM job with 2 GPUs (use with trainer=ddp).
# Adapt partition/account/time to your cluster; every key below is a submitit_slurm option.
defaults:
  - submitit_slurm

partition: ${oc.env:SLURM_PARTITION,gpu}
account: ${oc.env:SLURM_ACCOUNT,null}
timeout_min: 4320
nodes: 1
tasks_per_node: 2
gpus_per_node: 2
cpus_per_task: 8
mem_gb: 64
array_parallelism: 8
name: ${task_name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
setup:
  - export WANDB_MODE=${oc.env:WANDB_MODE,offline}
