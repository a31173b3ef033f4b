#!/usr/bin/env bash
# A short GPU call: training throughput (issue 3) and the IK benchmark (issue 5).
set -uo pipefail
export PYTHONUNBUFFERED=1 HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} HMG_CACHE_DIR=/tmp/hmg-cache
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
MINUTES=${MINUTES:-1.2} bash bench/gpu_issue3.sh 2>&1 | tail -30
timeout "${IK_S:-80}" python bench/ik.py --cpu-problems 8 --judge-problems 256 --out "$OUT/ik.json" 2>&1 | tee "$OUT/ik.txt" | tail -25
