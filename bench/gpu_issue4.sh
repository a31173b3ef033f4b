#!/usr/bin/env bash
# The GPU measurements of issue 4 in one device call (after gpu-bundle's install):
#   . /tmp/gpu-stage/env.sh && bash bench/gpu_issue4.sh
set -uo pipefail
OUT=${OUT:-out}; mkdir -p "$OUT"
export HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} PYTHONUNBUFFERED=1 HMG_CACHE_DIR=/tmp/hmg-cache
nvidia-smi -L | tee "$OUT/device.txt"
python bench/collision.py --out "$OUT/collision.json" 2>&1 | tee "$OUT/collision.txt"
python bench/collision.py --batch 16384 --out "$OUT/collision16k.json" 2>&1 | tail -9 | tee -a "$OUT/collision.txt"
python -m pytest -q -x -k cuda tests/test_collision.py tests/test_kinematics.py 2>&1 | tail -5 | tee "$OUT/pytest.txt"
