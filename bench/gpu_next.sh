#!/usr/bin/env bash
# Everything that waits for the GPU, ordered by value, for one warm machine (after the
# gpu-bundle install): the leg policy (train or RESUME, then eval), then the benchmarks.
#   MINUTES=8 bash bench/gpu_next.sh            # first call
#   RESUME=/tmp/loco/model_<it>.pt MINUTES=8 bash bench/gpu_next.sh   # later calls, same machine
set -uo pipefail
export PYTHONUNBUFFERED=1 HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} HMG_CACHE_DIR=/tmp/hmg-cache
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
PLAY=1 bash bench/gpu_issue3.sh 2>&1 | tail -60
if [ -n "${BENCH:-}" ]; then
  python bench/collision.py --out "$OUT/collision.json" 2>&1 | tail -20
  python bench/ik.py --out "$OUT/ik.json" 2>&1 | tail -20
  python bench/planning.py --out "$OUT/planning.json" 2>&1 | tail -30
  python bench/tasks.py --out "$OUT/tasks.json" 2>&1 | tail -15
fi
