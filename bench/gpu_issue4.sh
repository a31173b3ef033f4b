#!/usr/bin/env bash
# The GPU measurements of issue 4 in one device call (after gpu-bundle's install):
#   . /tmp/gpu-stage/env.sh && bash bench/gpu_issue4.sh
set -uo pipefail
OUT=${OUT:-out}; mkdir -p "$OUT"
export HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} PYTHONUNBUFFERED=1 HMG_CACHE_DIR=/tmp/hmg-cache
nvidia-smi -L | tee "$OUT/device.txt"
python bench/collision.py --out "$OUT/collision.json" 2>&1 | tee "$OUT/collision.txt"
