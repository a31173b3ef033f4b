#!/usr/bin/env bash
# The GPU measurements of issue 2, in one device call (after gpu-bundle's install):
#   . /tmp/gpu-stage/env.sh && bash bench/gpu_issue2.sh
set -uo pipefail
OUT=${OUT:-out}; mkdir -p "$OUT"
export HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} PYTHONUNBUFFERED=1
nvidia-smi -L | tee "$OUT/device.txt"
python -c "import torch, warp, mujoco, mujoco_warp; print('torch', torch.__version__, 'warp', warp.__version__, 'mujoco', mujoco.__version__)" | tee -a "$OUT/device.txt"
python bench/fk.py --out "$OUT/fk.json" 2>&1 | tee "$OUT/fk.txt"
python bench/sim_step.py --nworld 4096 --variants --out "$OUT/sim4096.json" 2>&1 | tee "$OUT/sim.txt"
python bench/sim_step.py --nworld 8192 --launches 10 --out "$OUT/sim8192.json" 2>&1 | tee -a "$OUT/sim.txt"
python -m hmg_warp.demo --num-envs 4096 --steps 200 2>&1 | tee "$OUT/demo.txt"
python -m pytest -q -x tests/test_kinematics.py tests/test_assets.py 2>&1 | tail -5 | tee "$OUT/pytest.txt"
