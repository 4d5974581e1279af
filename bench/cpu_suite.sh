#!/usr/bin/env bash
# The paper's claim on the CPU (BENCHMARKS.md, "The paper's claim on a CPU"): every cell, rerunnable.
#   bash bench/cpu_suite.sh compare TASK  # gnc β = 0 (SAC) and 0.05 × 5 seeds in one program,
#                                         # td3 and ddpg × 5 seeds: table, verdict, curves
#   bash bench/cpu_suite.sh beta TASK     # gnc β ∈ {0, 0.01, 0.02, 0.05, 0.1, 0.2} × 5 seeds, one program
#                                         # (drift at its own defaults, the README example's; any
#                                         # other task at the suite's settings, as its comparison)
#   bash bench/cpu_suite.sh drift         # which term moves Drift's policy, and how far (bench/drift_bias.py)
#   bash bench/cpu_suite.sh all           # every cell above: drift and point_mass, then MORE
# A cell already finished in the folder is kept (compare resumes); delete its folder to redo it.
# Settings are the same for every algorithm and task (Table 1's, except as said below); every
# run makes 100K env steps. Results, without checkpoints or parameters, go under
# measurements/cpu-suite-DATE-CPU/TASK/ (RESULTS= overrides it).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
CPU=$(python3 bench/machine_name.py --cpu)
RESULTS=${RESULTS:-measurements/cpu-suite-$(date -u +%F)-$CPU}
# Table 1 but the network width: 64 units, not 256 (256 is 16x the work per update; a 10-run
# dmc/CartpoleSwingup cell took over 4 min per 4K steps per run here, three hours a cell).
# 16 envs and 8 updates per env step (0.5 updates per transition); 10 evaluation episodes
# (Table 1's Test); the buffer (1e6), batch (256), learning rates, τ, γ, α and β are Table 1's.
SUITE="--num_envs 16 --hidden_size 64 --batch_size 256 --grad_updates_per_step 8 \
--num_eval_envs 10 --num_evals 10 --buffer_size 1000000 --learning_starts 8192"
MORE=${MORE:-"inverted_double_pendulum dmc/CartpoleSwingup"}  # the MuJoCo tasks, after the rest
steps() { echo 100000; }
dir() { echo "$RESULTS/${1//\//_}"; }

prune() {  # the committed results: metrics, configs, tables, plots; no checkpoints or params
  find "$1" -name checkpoints -type d -prune -exec rm -rf {} +
  find "$1" \( -name params.msgpack -o -name .lock \) -delete
}

compare() {
  local d; d=$(dir "$1"); mkdir -p "$d"
  python -m gnc_brax.compare --envs "$1" --algos gnc,td3,ddpg --sweep beta=0,0.05 --seeds 5 \
    --num_timesteps "$(steps "$1")" --out "$d/compare" --flags "$SUITE" 2>&1 \
    | tee "$d/compare.log" || [ "${PIPESTATUS[0]}" = 3 ]  # 3: a seed diverged (counted)
  prune "$d/compare"
}

beta() {  # 30 runs in one program
  local d flags=$SUITE; d=$(dir "$1"); mkdir -p "$d"
  [ "$1" = drift ] && flags="--num_evals 10"  # the README example's settings (the env's --help defaults)
  [ -f "$d/beta/summary.csv" ] && { echo "$1 beta sweep: finished earlier, kept"; return; }
  python train.py --env "$1" --algo gnc --sweep beta=0,0.01,0.02,0.05,0.1,0.2 --seeds 5 \
    --num_timesteps "$(steps "$1")" $flags --out "$d/beta" --overwrite 2>&1 \
    | tee "$d/beta.log" || [ "${PIPESTATUS[0]}" = 3 ]
  prune "$d/beta"
}

drift() {  # each term alone, then the regularizer with one critic, and with no a³ feature,
  # at the README example's own settings (the env's defaults), 100K steps, 5 seeds, β 0 and 0.05
  local d; d=$(dir drift)/terms; mkdir -p "$d"
  [ -f "$d/drift_bias.json" ] && { echo "drift terms: finished earlier, kept"; return; }
  for v in "gnc" "gnc-vp" "gnc-pr" "gnc-pr:--num_critics 1" "gnc-pr:--action_cube false"; do
    local algo=${v%%:*} extra="" name
    [[ $v == *:* ]] && extra=${v#*:}
    name=$algo$(echo "$extra" | sed 's/--num_critics 1/_one_critic/;s/--action_cube false/_no_cube/')
    python train.py --env drift --algo "$algo" --sweep beta=0,0.05 --seeds 5 \
      --num_timesteps 100000 --num_evals 10 $extra --out "$d/$name" --overwrite 2>&1 \
      | tee "$d/$name.log"
  done
  python bench/drift_bias.py "$d"/*/ --json "$d/drift_bias.json" 2>&1 | grep -v Warning \
    | tee "$d/drift_bias.txt"
  prune "$d"
}

case "${1:-all}" in
  compare) compare "$2" ;;
  beta) beta "$2" ;;
  drift) drift ;;
  all) compare drift; compare point_mass; drift; beta drift; beta point_mass
       for t in $MORE; do compare "$t"; done ;;
  *) echo "usage: bash bench/cpu_suite.sh compare TASK | beta TASK | drift | all" >&2; exit 2 ;;
esac
