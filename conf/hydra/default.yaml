# Run directories carry microseconds (%f) and the job's overrides, so jobs started in the same
# second never share a folder.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S_%f}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S_%f}
  subdir: ${hydra.job.num}_${hydra.job.override_dirname}
job:
  chdir: false
  config:
    override_dirname:
      # Paths would put '/' into folder names (nested, colliding run dirs): leave them out.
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
        - model.net.pretrained_path
        - model.net.pretrained_encoder
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${task_name}.log
