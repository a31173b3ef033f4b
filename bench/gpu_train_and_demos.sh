#!/usr/bin/env bash
# After a first training call (bench/gpu_issue3.sh into /tmp/loco): the legged source demos are
# recorded on the machine's CPUs with the policy that call exported (copied first), while the GPU
# resumes training from its last checkpoint for MINUTES more (into /tmp/loco as well). Both come
# back as two tars under $OUT: legged_demos.tgz (demos, logs, the policy they were recorded with)
# and train2.tgz (checkpoint, exported policy, logs, eval when PLAY=1).
#   . bench/gpu_min_env.sh && MINUTES=6 bash bench/gpu_train_and_demos.sh
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
rm -rf /tmp/pol1 /tmp/o_train2 && cp -r /tmp/loco/exported /tmp/pol1 || { echo "no /tmp/loco/exported: train first" >&2; exit 1; }
last=$(ls -t /tmp/loco/model_*.pt | head -1)
echo "demos with /tmp/pol1/policy.pt; training resumes $last"
OUT=/tmp/o_train2 RESUME="$last" MINUTES=${MINUTES:-6} bash bench/gpu_issue3.sh > /tmp/o_train2.txt 2>&1 &
train=$!
OUT=/tmp/o_demos POLICY=/tmp/pol1/policy.pt bash bench/gpu_legged_demos.sh
mv /tmp/o_demos/legged_demos.tgz "$OUT/"
wait "$train"
mv /tmp/o_train2.txt /tmp/o_train2/
grep -E "^it |saved|exported|budget" /tmp/o_train2/train_stdout.log | tail -4
tar czf "$OUT/train2.tgz" -C /tmp/o_train2 .
ls -la "$OUT"
