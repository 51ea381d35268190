# vimd on a CUDA PyTorch runtime. Build from the repository root:
#   docker build -f docker/Dockerfile -t vimd .
# Run with docker/run.sh (mounts datasets read-only, weights, logs, WANDB_*).
ARG BASE_IMAGE=pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime
FROM ${BASE_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    MPLBACKEND=Agg \
    WANDB_MODE=offline \
    VIMD_DATA_DIR=/data \
    VIMD_WEIGHTS_DIR=/weights \
    VIMD_LOG_DIR=/logs \
    VIMD_CACHE_DIR=/cache \
    NUMBA_CACHE_DIR=/cache/numba \
    MPLCONFIGDIR=/cache/matplotlib

# OpenCV-headless needs libgl-free basics only; git lets wandb record the commit.
RUN apt-get update \
    && apt-get install -y --no-install-recommends git libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

# A non-root user owning the code. The writable places (/logs, /cache) are writable by any uid
# (sticky, like /tmp): docker/run.sh runs as the caller's uid and mounts host folders there, and
# without a mount the synthetic world and numba's cache still find a writable /cache.
ARG UID=1000
ARG GID=1000
RUN groupadd --gid ${GID} vimd \
    && useradd --uid ${UID} --gid ${GID} --create-home --shell /bin/bash vimd \
    && mkdir -p /workspace/vimd /data /weights /logs /cache \
    && chown -R vimd:vimd /workspace /data /weights /logs /cache \
    && chmod 1777 /logs /cache

WORKDIR /workspace/vimd
# Dependencies first (cached layer), then the source. torch comes from the base image; pip
# keeps it because pyproject's lower bound is satisfied.
COPY --chown=vimd:vimd pyproject.toml README.md ./
COPY --chown=vimd:vimd src ./src
RUN pip install ".[slurm]" && pip install "onnx>=1.16" "onnxruntime>=1.18" "onnxscript>=0.1"
COPY --chown=vimd:vimd conf ./conf
COPY --chown=vimd:vimd train.py eval.py Makefile ./
COPY --chown=vimd:vimd notebooks ./notebooks
COPY --chown=vimd:vimd docs ./docs

USER vimd
# `paths.root_dir` falls back to the working directory; the env vars above route data,
# weights, logs and caches to the mounts.
ENTRYPOINT ["python"]
CMD ["train.py"]
