#!/usr/bin/env bash
# Issue 7 on the GPU machine's CPUs: record every task's legged source demo with a leg policy
# (default: the one bench/gpu_issue3.sh just exported), push_button first (it builds the Warp
# kernel cache the others share), then the other eight in parallel, one process each. The
# demos that succeeded come back as one tar under $OUT with each task's log.
#   POLICY=/tmp/loco/exported/policy.pt bash bench/gpu_legged_demos.sh
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
POLICY=${POLICY:-/tmp/loco/exported/policy.pt}
[ -f "$POLICY" ] || POLICY=hmg_warp/policies/g1_locomotion.pt
DIR=${DIR:-/tmp/legged_demos}; mkdir -p "$DIR/logs"
S=${REC_S:-420}
rec() { OMP_NUM_THREADS=1 timeout "$S" python -m hmg_warp.teleop --task "$1" --embodiment legged \
          --leg-policy "$POLICY" --out "$DIR" > "$DIR/logs/$1.log" 2>&1; echo "$1 rc=$?" >> "$DIR/logs/rc.txt"; }
echo "policy: $POLICY"
rec push_button
for t in ${TASKS:-box_lift box_lift_floor push_shelf_forward drill_lift drill_pnp box_table_to_shelf \
                   pick_drill_from_holder drill_lift_obstacle}; do rec "$t" & done
wait
cp "$POLICY" "$DIR/policy.pt"
for f in "$DIR"/logs/*.log; do echo "== $(basename "$f")"; tail -3 "$f"; done
cat "$DIR/logs/rc.txt"
tar czf "$OUT/legged_demos.tgz" -C "$DIR" .
