#!/usr/bin/env bash
# What GNC does inside training (BENCHMARKS.md, "What GNC does"), on the CPU suite's tasks: each
# cell gnc β = 0 (SAC) against 0.05 × 5 seeds in one program, with --mechanism_metrics on.
#   bash bench/mechanism_suite.sh cells TASK     # the CPU suite's settings (0.5 updates per
#                                                # transition): the mechanism curves and tables
#   bash bench/mechanism_suite.sh ratio TASK U   # U gradient updates per env step with 16 envs:
#                                                # U/16 updates per transition (16: Algorithm 1's one)
#   bash bench/mechanism_suite.sh all            # the four tasks' cells, then their ratio-1
#                                                # cells, then point_mass at U = 1 and 32
# Settings are bench/cpu_suite.sh's (Table 1's but 64 units), 100K env steps a run. A finished
# cell is kept. Results (no checkpoints or parameters) go under
# measurements/mechanism-DATE-MACHINE/ (RESULTS= overrides it); each cell's folder gets
# mechanism.md and mechanism_TASK.png (python -m gnc_brax.mechanism_report).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
MACHINE=${MACHINE:-$(python3 bench/machine_name.py)}
RESULTS=${RESULTS:-measurements/mechanism-$(date -u +%F)-$MACHINE}
SUITE="--num_envs 16 --hidden_size 64 --batch_size 256 --num_eval_envs 10 --num_evals 10 \
--buffer_size 1000000 --learning_starts 8192 --mechanism_metrics true"

cell() {  # TASK UPDATES_PER_ENV_STEP NAME
  local d="$RESULTS/${1//\//_}/$3"
  mkdir -p "$(dirname "$d")"
  if [ -f "$d/summary.csv" ]; then echo "$1 $3: finished earlier, kept"; return; fi
  date -u +%FT%TZ > "$d.date"
  python train.py --env "$1" --algo gnc --sweep beta=0,0.05 --seeds 5 --num_timesteps 100000 \
    $SUITE --grad_updates_per_step "$2" --out "$d" --overwrite 2>&1 | tee "$d.log" \
    || [ "${PIPESTATUS[0]}" = 3 ]  # 3: a seed diverged (counted)
  find "$d" -name checkpoints -type d -prune -exec rm -rf {} +
  find "$d" \( -name params.msgpack -o -name .lock \) -delete
  python -m gnc_brax.mechanism_report "$d" --out "$d" > /dev/null
}

case "${1:-all}" in
  cells) cell "$2" 8 cells ;;
  ratio) cell "$2" "$3" "ratio-$3" ;;
  all)
    for t in drift point_mass inverted_double_pendulum dmc/CartpoleSwingup; do cell $t 8 cells; done
    for t in point_mass inverted_double_pendulum dmc/CartpoleSwingup; do cell $t 16 ratio-16; done
    for u in 1 32; do cell point_mass $u ratio-$u; done ;;
  *) echo "usage: bash bench/mechanism_suite.sh cells TASK | ratio TASK U | all" >&2; exit 2 ;;
esac
