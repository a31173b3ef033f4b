#!/usr/bin/env bash
# On a warm GPU machine after the gpu-bundle install (. .gpu/5/env.sh): the CUDA parity tests of
# the collision, FK, planner and IK kernels, then the benches of gpu_next.sh (STEPS, default
# "collision planning"). PYT_WHEELS: a folder of pytest wheels (pytest pluggy iniconfig pygments
# packaging) installed only where the image lacks them; HMG_SPHERES_CACHE: a carried copy of
# ~/.cache/hmg_warp (its spheres/ saves the fit).
set -uo pipefail
export HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi -L
W=""
for m in pytest pluggy iniconfig pygments packaging; do
  python -c "import $m" 2>/dev/null || W="$W $(ls "${PYT_WHEELS:-.gpu/pyt}"/$m-*.whl 2>/dev/null)"
done
if [ -n "${W// /}" ]; then python -m pip install -q --no-index --no-deps --target /tmp/pyt $W && export PYTHONPATH=$PYTHONPATH:/tmp/pyt; fi
HMG_CACHE_DIR=${HMG_SPHERES_CACHE:-/tmp/hmg-cache} timeout "${TEST_S:-200}" python -m pytest -q -x -p no:cacheprovider \
  tests/test_collision.py::test_cuda_matches_cpu tests/test_kinematics.py::test_cuda_matches_cpu \
  tests/test_planning.py::test_cuda_plans_match_cpu tests/test_planning.py::test_cuda_routes_match_cpu tests/test_ik.py::test_cuda_graph_solve_matches_uncaptured \
  tests/test_ik.py::test_cuda_graph_tracking_matches_uncaptured "tests/test_ik.py::test_variable_jacobian_matches_finite_differences" \
  tests/test_ik.py::test_cuda_solves_and_tracking_match_cpu 2>&1 \
  | tail -15 | tee "$OUT/cuda_tests.log"
STEPS=${STEPS:-"collision planning"} bash bench/gpu_next.sh
