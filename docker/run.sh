#!/usr/bin/env bash
# Run vimd in its container with the datasets read-only, weights, logs and W&B settings mounted.
#
#   docker/run.sh                                   # python train.py (the demo)
#   docker/run.sh train.py experiment=paper_void150 trainer=gpu
#   docker/run.sh eval.py ckpt_path=/logs/train/runs/<run>/checkpoints/last.ckpt data=void
#   docker/run.sh -m vimd.workflow.report /logs/train/multiruns/<sweep>
#
# Environment: VIMD_DATA_DIR (host datasets, default ./data), VIMD_WEIGHTS_DIR (./weights),
# VIMD_LOG_DIR (./logs), VIMD_CACHE_DIR (./.cache/vimd: the generated synthetic world, cached
# priors, numba's compiled kernels), IMAGE (vimd), GPUS (all; "" for CPU), WANDB_* are passed
# through. The container runs as your uid/gid, so every writable mount is a host folder you own.
# DRY_RUN=1 prints the docker command instead of running it.
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE="${IMAGE:-vimd}"
DATA_DIR="$(realpath -m "${VIMD_DATA_DIR:-./data}")"
WEIGHTS_DIR="$(realpath -m "${VIMD_WEIGHTS_DIR:-./weights}")"
LOG_DIR="$(realpath -m "${VIMD_LOG_DIR:-./logs}")"
CACHE_DIR="$(realpath -m "${VIMD_CACHE_DIR:-./.cache/vimd}")"
GPUS="${GPUS-all}"
mkdir -p "$LOG_DIR" "$WEIGHTS_DIR" "$CACHE_DIR"

args=(--rm --ipc=host
  --user "$(id -u):$(id -g)"
  -v "$DATA_DIR":/data:ro
  -v "$WEIGHTS_DIR":/weights:ro
  -v "$LOG_DIR":/logs
  -v "$CACHE_DIR":/cache
  -e VIMD_CACHE_DIR=/cache
  -e NUMBA_CACHE_DIR=/cache/numba
  -e MPLCONFIGDIR=/cache/matplotlib
  -e HOME=/cache/home
  -e WANDB_MODE="${WANDB_MODE:-offline}")
[[ -t 0 ]] && args+=(-it)
[[ -n "$GPUS" ]] && args+=(--gpus "$GPUS")
# Pass every WANDB_* variable (API key, project, entity, ...) without printing it.
while IFS='=' read -r name _; do
  [[ "$name" == WANDB_* && "$name" != WANDB_MODE ]] && args+=(-e "$name")
done < <(env)

if [[ -n "${DRY_RUN:-}" ]]; then
  printf '%q ' docker run "${args[@]}" "$IMAGE" "${@:-train.py}"
  echo
  exit 0
fi
exec docker run "${args[@]}" "$IMAGE" "${@:-train.py}"
