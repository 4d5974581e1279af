#!/usr/bin/env bash
# Issue 43's measurement: population-based training over 8 members against the plain 8-member
# sweep of the same compute (the same members, no exploits), 5 repeats (seeds 2r and 2r+1).
#   bash bench/pbt_cpu.sh TASK    # drift or point_mass; then python bench/pbt_table.py RESULTS
# Members: the issue's example, gnc --sweep beta=0,0.02,0.05,0.1 --seeds 2; --pbt_every 2 (the
# default). Each task at its own defaults (train.py --env TASK --help) but the budget below.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
TASK=$1
RESULTS=${RESULTS:-measurements/pbt-cpu}
case $TASK in
  drift) BUDGET="--num_timesteps 60000 --num_evals 20" ;;
  point_mass) BUDGET="--num_timesteps 24000 --num_evals 12" ;;
  *) echo "bench/pbt_cpu.sh: TASK is drift or point_mass" >&2; exit 2 ;;
esac
for r in 0 1 2 3 4; do
  for mode in pbt plain; do
    d=$RESULTS/$TASK/$mode-$r
    [ -f "$d/summary.csv" ] && { echo "$d: finished earlier, kept"; continue; }
    extra=""; [ $mode = pbt ] && extra="--pbt"
    python train.py --env "$TASK" --algo gnc --sweep beta=0,0.02,0.05,0.1 --seeds 2 \
      --seed $((2 * r)) $BUDGET $extra --out "$d" --overwrite --compile_cache "" 2>&1 \
      | tail -n 30 > "$d.log" || [ "${PIPESTATUS[0]}" = 3 ]  # 3: a member diverged (counted)
    find "$d" -name checkpoints -type d -prune -exec rm -rf {} +
    find "$d" \( -name params.msgpack -o -name .lock \) -delete
  done
done
