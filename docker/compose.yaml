# docker compose -f docker/compose.yaml run --rm vimd train.py experiment=paper_void150
services:
  vimd:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vimd
    ipc: host
    volumes:
      - ${VIMD_DATA_DIR:-../data}:/data:ro
      - ${VIMD_WEIGHTS_DIR:-../weights}:/weights:ro
      - ${VIMD_LOG_DIR:-../logs}:/logs
      - ${VIMD_CACHE_DIR:-../.cache/vimd}:/cache
    environment:
      - WANDB_MODE=${WANDB_MODE:-offline}
      - NUMBA_CACHE_DIR=/cache/numba
      - MPLCONFIGDIR=/cache/matplotlib
      - WANDB_API_KEY
      - WANDB_PROJECT
      - WANDB_ENTITY
      - WANDB_BASE_URL
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
