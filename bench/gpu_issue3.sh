#!/usr/bin/env bash
# Issue 3 on the GPU machine: train (or resume) the leg policy for MINUTES, then copy the
# run (checkpoint, exported policy, logs) to $OUT. RESUME=<checkpoint> continues a run;
# TRAIN_ARGS and PLAY_ARGS pass more options (e.g. TRAIN_ARGS="--entropy-coef 0.002",
# PLAY_ARGS="--upper-body-level 0").
set -uo pipefail
export PYTHONUNBUFFERED=1
export HMG_G1_DIR=${HMG_G1_DIR:-/tmp/gpu-data/g1}
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
RUN=${RUN:-/tmp/loco}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
args=(--num-envs "${NUM_ENVS:-4096}" --max-iterations "${ITERS:-5000}" --max-minutes "${MINUTES:-7}" --log-dir "$RUN")
[ -n "${RESUME:-}" ] && args+=(--resume "$RESUME")
read -r -a more <<< "${TRAIN_ARGS:-}"; args+=("${more[@]}")
python train/locomotion.py "${args[@]}" 2>&1 | grep -v -E '^\s+\(|^\s+\)|Model\(|^\)|MLP\(|EmpiricalNormalization|GaussianDistribution' | tee -a "$OUT/train_stdout.log"
last=$(ls -t "$RUN"/model_*.pt | head -1)
cp "$last" "$OUT/"; cp -r "$RUN/exported" "$OUT/" 2>/dev/null; cp "$RUN/train.log" "$OUT/" 2>/dev/null
tar czf "$OUT/tb.tgz" -C "$RUN" $(cd "$RUN" && ls events.out.tfevents.* 2>/dev/null) 2>/dev/null
ls -la "$OUT"
if [ -n "${PLAY:-}" ] && [ -f "$RUN/exported/policy.pt" ]; then
  read -r -a pmore <<< "${PLAY_ARGS:-}"
  python train/locomotion.py play --checkpoint "$RUN/exported/policy.pt" --num-envs "${PLAY_ENVS:-1080}" \
    --json-out "$OUT/eval.json" "${pmore[@]}" 2>&1 | grep -v -E 'Warp|^\s*$' | tee "$OUT/eval.txt" | head -40
fi
