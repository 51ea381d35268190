# Run and sweep directories carry microseconds (%f), so jobs started in the same second never
# share a folder; multirun jobs get numbered sub-folders.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S_%f}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S_%f}
  # One folder per job, by number: override lists make names longer than a file name may be
  # (each job's overrides are in <job>/.hydra/overrides.yaml, which vimd-report reads).
  subdir: ${hydra.job.num}
# No .hydra/ from Hydra itself: train.py / eval.py write it
# (vimd.workflow.runs.records.write_records) once the job has been validated, so a mistyped
# resume never overwrites a run's record.
output_subdir: null
# A run folder that cannot be created (a read-only log folder): one line and exit status 2.
callbacks:
  writable_run_dir:
    _target_: vimd.workflow.runtime.WritableRunDir
job:
  chdir: false
  config:
    override_dirname:
      # override_dirname names W&B runs; paths would only make those names unreadable.
      exclude_keys:
        - ckpt_path
        - hydra.run.dir
        - hydra.sweep.dir
        - hydra.launcher.submitit_folder
        - paths.root_dir
        - paths.data_dir
        - paths.cache_dir
        - paths.log_dir
        - paths.weights_dir
        - data.root
        - data.prepared_root
        - data.relative_depth_root
        - model.backbone.weights_path
        - model.net.checkpoint
        - model.net.cost.features.pretrained_path
        - model.net.pretrained_encoder
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${task_name}.log
