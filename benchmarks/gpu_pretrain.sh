#!/usr/bin/env bash
# GPU section of issue 20 (one H100, at most ~10 minutes with the suite): pre-train the larger
# stand-in of `make_demo_checkpoint.py --profile gpu` (wall-clock schedule of 5 minutes, bf16), read
# its per-window accuracy against constant velocity, then adapt it on the benchmark suite (1 seed,
# CPU workers) next to the baselines and the unadapted network.
#   bash benchmarks/gpu_pretrain.sh        # logs, the stand-in and the suite JSON go to $OUT/pretrain
#   SMOKE=1 bash benchmarks/gpu_pretrain.sh  # the same path on the CPU at toy size (logic check)
set -euo pipefail
export PYTHONUNBUFFERED=1
cd "$(dirname "$0")/.."
DIR="${OUT:-$PWD/gpu-check-logs}/pretrain"
mkdir -p "$DIR"
PY="${PYTHON:-python}"
if [ "${SMOKE:-0}" = 1 ]; then
    PRETRAIN=(--profile gpu --device cpu --precision fp32 --width 48 --depth 6 --heads 3 --batch 2
              --sequences 2 --frames 20 --steps 3 --schedule-minutes 0 --flow-warmup 1 --threads 1)
    SUITE=(--quick --workers 1)
else
    PRETRAIN=(--profile gpu --render-workers 14 --threads 4)
    SUITE=(--only suite --seeds 1 --workers 12)
fi
timeout 540 "$PY" scripts/make_demo_checkpoint.py "${PRETRAIN[@]}" --eval-every 500 \
    --state "$DIR/state" --out "$DIR/stand-in.safetensors" 2>&1 | tee "$DIR/pretrain.log"
timeout 180 "$PY" benchmarks/stand_in_diagnosis.py --windows-only --checkpoint "$DIR/stand-in.safetensors" \
    2>&1 | tee "$DIR/diagnosis.log"
timeout 300 "$PY" benchmarks/adaptation.py "${SUITE[@]}" --threads 1 --json "$DIR/suite.json" \
    "backbone.source=$DIR/stand-in.safetensors" 2>&1 | tee "$DIR/suite.log"
