# Weights & Biases. Offline by default (runs land in <run dir>/wandb; `wandb sync` uploads
# them later); online when WANDB_MODE=online is set or with `logger.wandb.mode=online`.
wandb:
  _target_: vimd.workflow.loggers.WandbLogger
  project: ${oc.env:WANDB_PROJECT,vimd}
  entity: ${oc.env:WANDB_ENTITY,null}
  # e.g. "train[ablation=no_gru,seed=1]" in a sweep, "train[]" for a plain run
  name: ${task_name}[${hydra:job.override_dirname}]
  group: ${task_name}
  tags: ${tags}
  save_dir: ${paths.output_dir}
  # `offline` must stay false: WandbLogger would then force WANDB_MODE=dryrun, ignoring `mode`.
  offline: false
  mode: ${oc.env:WANDB_MODE,offline}
  log_model: false
  prefix: ""
  job_type: ${task_name}
