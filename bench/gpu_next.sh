#!/usr/bin/env bash
# Everything that waits for the GPU, ordered by value, for one warm machine (after the
# gpu-bundle install, or in fewer calls bench/gpu_min_bundle.sh's: . bench/gpu_min_env.sh).
# Each step has its own timeout and writes under $OUT as it finishes, so a call stopped early
# still brings back what ran.
#   STEPS="ik loco" MINUTES=5 bash bench/gpu_next.sh
#   RESUME=/tmp/loco/model_<it>.pt STEPS=loco MINUTES=8 bash bench/gpu_next.sh   # same machine
# loco resumes the committed checkpoint (train/checkpoints/) unless RESUME is set ('' = fresh).
# Steps: ik (issue 5, re-measures the coalesced IK layout), omp (the planners at 16 and 1 OpenMP threads), loco (issue 3: train or RESUME, then
# eval), generate (issue 8: DGSR and demos/h, HMG vs DexMimicGen+; GEN_TASKS, GEN_METHODS, GEN_ROUTE ("1 0": also without base routes) and
# GEN_ATTEMPTS narrow it), legged (issue 8: the legged
# generator with the policy loco just trained, else the shipped one), planning (issue 6),
# planning_small (the same at PLAN_SAMPLES=64 candidates: the base's 20 ms target against success),
# losplit (issue 3: physics / torch env / policy / update time of a training iteration),
# collision (issue 4), reduce (issue 4: the kernels' row reductions, bench/collision_reduce.py), ik_kernels
# (issue 5: the IK's normal equations and LM step alone, bench/ik_kernels.py), tasks (issue 7), warm (the generator's kernels compiled, nothing timed), merge (issue 10:
# bench/dataset_merge.py; MERGE_BASE=<an older datasets.py> also runs that one), ray (issue 10; on a fresh
# machine its plain warm-up compiles the generator's kernels, 283 s on an H200: compile in a call before,
# or carry a kernel cache that WARPCACHE=1 left in $OUT: its parts in .gpu/wc, one call
# `mkdir -p /tmp/warpcache && cat .gpu/wc/warpcache.* | xz -dc | tar -x -C /tmp`; sm_90, H100 and H200 alike;
# the ray step then fits in one call; needs Ray: bench/gpu_ray_bundle.sh packs it for one
# extra call, or build the whole bundle from
# a pyproject whose dependencies include ray):
#   mkdir /tmp/proj && cd /tmp/proj && git init -q && sed -e '/imageio-ffmpeg/d' \
#     -e 's/^    "tqdm>=4.60",/    "tqdm>=4.60", "ray>=2.40",/' /work/main/pyproject.toml > pyproject.toml \
#     && ../shared/tools/gpu-bundle --project /tmp/proj --data <g1 dir>:g1
set -uo pipefail
# one OpenMP thread, as `python -m hmg_warp.generate` sets it (figures before 2026-12-25 ran with the default)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
export PYTHONUNBUFFERED=1 HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1} HMG_CACHE_DIR=/tmp/hmg-cache
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi -L
for step in ${STEPS:-ik loco generate planning collision tasks}; do
  case $step in
    ik) timeout "${IK_S:-200}" python bench/ik.py --out "$OUT/ik.json" > "$OUT/ik.log" 2>&1; tail -12 "$OUT/ik.log" ;;
    loco) RESUME=${RESUME-train/checkpoints/g1_locomotion_it2349.pt} PLAY=1 bash bench/gpu_issue3.sh 2>&1 | tail -40 ;;
    generate) timeout "${GEN_S:-300}" python bench/generate.py --num-envs "${GEN_ENVS:-4096}" \
        --num-demos "${GEN_DEMOS:-4096}" ${GEN_ATTEMPTS:+--max-attempts $GEN_ATTEMPTS} ${GEN_TASKS:+--tasks $GEN_TASKS} ${GEN_ROUTE:+--base-route $GEN_ROUTE} \
        ${GEN_METHODS:+--methods $GEN_METHODS} --out "$OUT/generate.json" > "$OUT/generate.log" 2>&1; tail -8 "$OUT/generate.log" ;;
    legged) pol=${LEG_POLICY:-/tmp/loco/exported/policy.pt}; [ -f "$pol" ] || pol=hmg_warp/policies/g1_locomotion.pt
      timeout "${LEG_S:-240}" python bench/generate.py --embodiment legged --leg-policy "$pol" --methods hmg \
        --num-envs "${LEG_ENVS:-1024}" --num-demos "${LEG_DEMOS:-1024}" --tasks ${LEG_TASKS:-push_button} \
        --out "$OUT/generate_legged.json" > "$OUT/generate_legged.log" 2>&1; tail -6 "$OUT/generate_legged.log" ;;
    planning) timeout "${PLAN_S:-360}" python bench/planning.py --out "$OUT/planning.json" > "$OUT/planning.log" 2>&1; tail -15 "$OUT/planning.log" ;;
    omp) for t in ${OMP_COMPARE:-16 1}; do  # the planners with 16 OpenMP threads (the figures before 2026-12-25) and 1
           OMP_NUM_THREADS=$t timeout "${OMP_S:-240}" python bench/planning.py --arm-retry-samples 0 --base-lean-samples \
             --no-one-pass-baseline --out "$OUT/planning_omp$t.json" > "$OUT/planning_omp$t.log" 2>&1
           echo "OMP_NUM_THREADS=$t"; tail -6 "$OUT/planning_omp$t.log"; done ;;
    planning_small) timeout "${PLAN_S:-360}" python bench/planning.py --samples "${PLAN_SAMPLES:-64}" --arm-retry-samples 0 \
        --out "$OUT/planning_s${PLAN_SAMPLES:-64}.json" > "$OUT/planning_small.log" 2>&1; tail -15 "$OUT/planning_small.log" ;;
    losplit) timeout "${SPLIT_S:-240}" python bench/loco_split.py --out "$OUT/loco_split.json" > "$OUT/loco_split.log" 2>&1; tail -22 "$OUT/loco_split.log" ;;
    ik_kernels) timeout 150 python bench/ik_kernels.py --out "$OUT/ik_kernels.json" > "$OUT/ik_kernels.log" 2>&1; tail -12 "$OUT/ik_kernels.log" ;;
    reduce) timeout 150 python bench/collision_reduce.py --out "$OUT/collision_reduce.json" > "$OUT/collision_reduce.log" 2>&1; tail -14 "$OUT/collision_reduce.log" ;;
    collision) timeout 120 python bench/collision.py --out "$OUT/collision.json" > "$OUT/collision.log" 2>&1; tail -12 "$OUT/collision.log" ;;
    ray) timeout "${RAY_S:-570}" python bench/ray_overhead.py ${RAY_ARGS:-} --out "$OUT/ray_overhead.json" > "$OUT/ray.log" 2>&1; tail -4 "$OUT/ray.log" ;;
    merge) for m in "" ${MERGE_BASE:-}; do  # the merge alone; MERGE_BASE: another commit's datasets.py, the same run
        timeout "${MERGE_S:-150}" python bench/dataset_merge.py --episodes "${MERGE_EPS:-4096}" --frames "${MERGE_FRAMES:-400}" \
          --repeats 2 ${m:+--module $m} --out "$OUT/dataset_merge${m:+_base}.json" >> "$OUT/merge.log" 2>&1; done; tail -4 "$OUT/merge.log" ;;
    tasks) timeout 200 python bench/tasks.py --out "$OUT/tasks.json" > "$OUT/tasks.log" 2>&1; tail -12 "$OUT/tasks.log" ;;
    warm) timeout "${WARM_S:-420}" python bench/cold_start.py --workers "${WARM_WORKERS:-16}" --out "$OUT/cold_start.json" \
        > "$OUT/warm.log" 2>&1; tail -2 "$OUT/warm.log" ;;  # compiles the generator's kernels (283 s on one thread, H200)
  esac
done
# WARPCACHE=1: the kernel cache comes back in $OUT (xz parts of 15 MiB) for a later machine's call
[ -n "${WARPCACHE:-}" ] && tar -C /tmp -cf - warpcache | xz -T0 -6 | split -b 15M -d - "$OUT/warpcache.tar.xz." \
  && ls -la "$OUT"/warpcache.*
