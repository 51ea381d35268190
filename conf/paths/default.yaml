# Roots for data, caches and logs; each can be set from the environment.
# root_dir: VIMD_ROOT, which train.py / eval.py set to the directory they are started from when
# it is unset (so relative paths never depend on Hydra's run dir). The fallback `.` is that
# same directory (Hydra does not change the working directory: hydra.job.chdir=false). No
# `${hydra:...}` here: multirun resolves hydra.sweep.dir (which uses log_dir) before Hydra's
# job config exists, and oc.env resolves its default even when the variable is set.
root_dir: ${oc.env:VIMD_ROOT,.}
data_dir: ${oc.env:VIMD_DATA_DIR,${paths.root_dir}/data}
cache_dir: ${oc.env:VIMD_CACHE_DIR,${paths.root_dir}/.cache/vimd}
log_dir: ${oc.env:VIMD_LOG_DIR,${paths.root_dir}/logs}
weights_dir: ${oc.env:VIMD_WEIGHTS_DIR,${paths.root_dir}/weights}
# The run directory Hydra created for this job (checkpoints/, metrics.json, .hydra/).
output_dir: ${hydra:runtime.output_dir}
