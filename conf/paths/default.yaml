# Roots for data, caches and logs; each can be set from the environment.
root_dir: ${oc.env:VIMD_ROOT,${hydra:runtime.cwd}}
data_dir: ${oc.env:VIMD_DATA_DIR,${paths.root_dir}/data}
cache_dir: ${oc.env:VIMD_CACHE_DIR,${paths.root_dir}/.cache/vimd}
log_dir: ${oc.env:VIMD_LOG_DIR,${paths.root_dir}/logs}
weights_dir: ${oc.env:VIMD_WEIGHTS_DIR,${paths.root_dir}/weights}
# The run directory Hydra created for this job (checkpoints/, metrics.json, .hydra/).
output_dir: ${hydra:runtime.output_dir}
