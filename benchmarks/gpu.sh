#!/usr/bin/env bash
# Prepared one-call GPU check (H100 / H200, at most 12 minutes): VGGT-1B random weights,
# windowed inference FPS and peak memory at 518x154 for S = 10 / 100 / 200 and 518x518 for S = 10
# (bf16, with / without token merging) next to the inference plan; training-step time + peak
# memory for heads / heads+global / full, and the kitti recipe's own real-size step (GPAModule
# under Lightning, bf16-mixed, S = 10 at 518x518 and 154x518) next to `gpa-adapt plan`.
# Logic check without a GPU: python benchmarks/gpu_check.py --device cpu --smoke
#   bash benchmarks/gpu.sh            # log and JSON go to $OUT if set, else ./gpu-check-logs
set -euo pipefail
export PYTHONUNBUFFERED=1
cd "$(dirname "$0")/.."
LOG_DIR="${OUT:-$PWD/gpu-check-logs}"
mkdir -p "$LOG_DIR"
LOG="$LOG_DIR/gpu_check.log"
PY="${PYTHON:-python}"
if ! "$PY" -c "import gpa_adapt" 2>/dev/null; then
    "$PY" -m pip install -e . --no-deps -q 2>&1 | tail -n 3 | tee -a "$LOG"
fi
{
    date -u
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
    "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.is_available())"
} 2>&1 | tee -a "$LOG"
timeout 690 "$PY" benchmarks/gpu_check.py --device cuda --out "$LOG_DIR/gpu_check.json" 2>&1 | tee -a "$LOG"
