#!/usr/bin/env bash
# GPU check (issue 14): one prepared script for a machine with a CUDA GPU.
#
#   bash benchmarks/gpu_check.sh            # from the repository root or anywhere
#
# 1. checks that torch sees a CUDA device (and exits 2 with one clear line when it does not:
#    no hang, no half-run benchmark);
# 2. runs benchmarks/bench_models.py on CUDA: eager fp32, bf16 autocast, torch.compile, a CUDA
#    graph of the fixed-iteration refiner (BN folded, 3 iterations) and torch.compile with CUDA
#    graphs (mode=reduce-overhead), with SML beside it,
#    and prints its table (target: vimd <= 10 ms per 480x640 frame on an H100; paper 19.6 ms
#    on an RTX 2080 Ti);
# 3. runs a short training on the synthetic world (trainer=gpu, 1 epoch, 20 batches, csv
#    logger) and prints its wall time and training steps per second.
#
# Every step runs under `timeout`, so a stuck driver or compile cannot hang the machine's lease.
# Environment: PY (python with torch; default .venv/bin/python, else python3), OUT (output
# folder; default a temporary one), BENCH_TIMEOUT / TRAIN_TIMEOUT (seconds: 420 / 240),
# BENCH_ARGS (extra bench_models.py arguments, e.g. "--runtimes torch cudagraph").
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
made_out=0
[ -n "${OUT:-}" ] || { OUT=$(mktemp -d -t vimd-gpu-check-XXXXXX); made_out=1; }
BENCH_TIMEOUT=${BENCH_TIMEOUT:-420}
TRAIN_TIMEOUT=${TRAIN_TIMEOUT:-240}
# A machine without `pip install -e .` still finds the package.
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
export WANDB_MODE=offline MPLBACKEND=Agg VIMD_CACHE_DIR=${VIMD_CACHE_DIR:-$OUT/cache}
mkdir -p "$OUT"

echo "== gpu_check: $PY, output in $OUT"
set +e
timeout 120 "$PY" - <<'EOF'
import sys

import torch

if not torch.cuda.is_available():
    print(
        f"gpu_check: no CUDA device: torch {torch.__version__} (CUDA build {torch.version.cuda}) "
        "sees none (torch.cuda.is_available() is False); nothing to check",
        file=sys.stderr,
    )
    sys.exit(2)
p = torch.cuda.get_device_properties(0)
print(f"gpu_check: {p.name}, {p.total_memory / 2**30:.0f} GiB, torch {torch.__version__}, "
      f"CUDA {torch.version.cuda}, bf16 {torch.cuda.is_bf16_supported()}")
EOF
rc=$?
set -e
if [ "$rc" != 0 ]; then
    # 124: the CUDA probe itself timed out (a driver that does not answer).
    [ "$rc" = 124 ] && echo "gpu_check: the CUDA probe timed out after 120 s" >&2
    [ "$rc" != 2 ] && [ "$rc" != 124 ] && echo "gpu_check: the CUDA probe failed (exit $rc)" >&2
    [ "$made_out" = 1 ] && rm -rf "$OUT"
    exit 2
fi
command -v nvidia-smi >/dev/null && timeout 30 nvidia-smi --query-gpu=name,driver_version,memory.used,memory.total,utilization.gpu --format=csv || true

echo "== gpu_check: model benchmark on CUDA (timeout ${BENCH_TIMEOUT} s)"
# shellcheck disable=SC2086  # BENCH_ARGS is a word list on purpose
bench_rc=0
timeout "$BENCH_TIMEOUT" "$PY" benchmarks/bench_models.py --device cuda --runs 50 --warmup 10 \
    --quick ${BENCH_ARGS:-} 2>&1 | tee "$OUT/bench_models.txt" || bench_rc=$?

echo "== gpu_check: short training on the synthetic world (timeout ${TRAIN_TIMEOUT} s)"
t0=$(date +%s.%N)
train_rc=0
timeout "$TRAIN_TIMEOUT" "$PY" train.py trainer=gpu trainer.max_epochs=1 \
    trainer.limit_train_batches=20 trainer.limit_val_batches=4 trainer.limit_test_batches=4 \
    trainer.num_sanity_val_steps=0 trainer.log_every_n_steps=1 logger=csv \
    "hydra.run.dir=$OUT/train" >"$OUT/train.txt" 2>&1 || train_rc=$?
tail -n 25 "$OUT/train.txt"
t1=$(date +%s.%N)
"$PY" - "$OUT/train" "$t0" "$t1" <<'EOF'
import csv
import sys
from pathlib import Path

run, t0, t1 = Path(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
logs = sorted(run.glob("csv/version_*/*.csv"))
steps = 0
if logs:
    with logs[0].open() as f:
        steps = len({r["step"] for r in csv.DictReader(f) if r.get("train/loss_step")})
print(f"gpu_check: training wall {t1 - t0:.1f} s (data generation, fit, test), "
      f"{steps} logged training steps; run dir {run}")
EOF
echo "== gpu_check: done (benchmark exit $bench_rc, training exit $train_rc; 124 = timed out);"
echo "   tables in $OUT/bench_models.txt, training log in $OUT/train.txt"
[ "$bench_rc" = 0 ] && [ "$train_rc" = 0 ]
