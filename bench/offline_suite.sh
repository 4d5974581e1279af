#!/usr/bin/env bash
# The paper's offline half on a CPU (BENCHMARKS.md, "Offline: GNC-BC against TD3+BC, IQL, BCQ"):
#   bash bench/offline_suite.sh datasets TASK   # D4RL's kinds from one SAC run of ours (datasets make)
#   bash bench/offline_suite.sh cells TASK      # 4 kinds x {gnc-bc, td3-bc, iql, bcq} x 5 seeds, in
#                                               # both settings (below); one program per cell
#   bash bench/offline_suite.sh table           # offline.md/json and the curves (gnc_brax.offline_report)
#   bash bench/offline_suite.sh all             # every TASK's datasets and cells, then the table
# TASKS: point_mass inverted_double_pendulum dmc/CartpoleSwingup. A dataset or cell already
# finished is kept; delete it to redo it. Datasets (tens of MB) go to $DATASETS, outside git;
# their records (python -m gnc_brax.datasets info --json) and every cell's metrics and configs
# go under measurements/offline-DATE-CPU/ (RESULTS= overrides it). The cells are committed
# packed, as cells.tar.gz (two thousand small files otherwise); `table` unpacks it when the
# folder is missing, `cells` packs it again after each task.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
CPU=$(python3 bench/machine_name.py --cpu)
RESULTS=${RESULTS:-measurements/offline-$(date -u +%F)-$CPU}
DATASETS=${DATASETS:-datasets/offline-suite}
TASKS=${TASKS:-"point_mass inverted_double_pendulum dmc/CartpoleSwingup"}
KINDS="medium medium-replay expert medium-expert"
ALGOS="gnc-bc td3-bc iql bcq"
# The CPU's scale: 1e4 updates on point_mass, 5e3 on the MuJoCo tasks, whose evaluations cost
# more (App. G: 1e6), 10 evaluations of 10 episodes each (App. G: every 5000 updates); every
# network a quarter of its published width (256 -> 64; BCQ's 400-300 -> 100-75, its VAE's 750 ->
# 188). 5 seeds in one vmapped program per cell. UPDATES= overrides the task's count.
updates() { if [ -n "${UPDATES:-}" ]; then echo "$UPDATES"; elif [ "$1" = point_mass ]; then echo 10000; else echo 5000; fi; }
common() { local u; u=$(updates "$1"); echo "--num_updates $u --eval_every $((u / 10)) --num_eval_envs 10 --seeds 5"; }
# App. G: one set shared by every algorithm (Table 1's learning rates and batch, App. E's
# 3-layer critics, GNC-BC's state normalization and unscaled rewards), targets copied every 100
# updates. What defines a method stays its own (TD3+BC's α and delay, IQL's expectile and
# temperature, BCQ's Φ, λ, n and VAE). BCQ's networks have no --critic_layers (its code's 2).
APPG="--lr_actor 3e-4 --lr_critic 3e-4 --batch_size 256 --hidden_size 64 --tau 1 \
--target_period 100 --normalize_obs true --reward_scale 1"
appg() { case $1 in bcq) echo "$APPG --vae_hidden_size 188" ;; *) echo "$APPG --critic_layers 3" ;; esac; }
# Each method's own published defaults (gnc_brax/agents/*.py DEFAULTS), widths scaled as above.
# GNC-BC's own are App. G's: its cell is run once, in appendix-g, and read for both tables.
own() { case $1 in bcq) echo "--hidden_size 100 --vae_hidden_size 188" ;; *) echo "--hidden_size 64" ;; esac; }
# The behaviour run (SAC, the CPU suite's settings) and each dataset's size; medium is the
# epoch a third of the way from the random to the expert return, so evaluations are frequent.
MAKE="--kind all --size 100000 --num_envs 16 --hidden_size 64 --batch_size 256 \
--grad_updates_per_step 8 --num_eval_envs 10 --seed 0"
behaviour() {
  case $1 in
    point_mass) echo "--num_timesteps 50000 --num_evals 50 --learning_starts 1024" ;;
    inverted_double_pendulum) echo "--num_timesteps 120000 --num_evals 30 --learning_starts 8192" ;;
    *) echo "--num_timesteps 150000 --num_evals 30 --learning_starts 8192" ;;
  esac
}
name() { echo "${1//\//_}"; }

prune() {  # the committed results: metrics and configs; no checkpoints, params, TensorBoard
  # copies of metrics.jsonl or per-cell plots (the table draws every cell's curves)
  find "$1" -name checkpoints -type d -prune -exec rm -rf {} +
  find "$1" \( -name params.msgpack -o -name .lock -o -name 'events.out.tfevents.*' \
    -o -name curves.png \) -delete
}

datasets() {
  local t=$1 n; n=$(name "$1"); mkdir -p "$DATASETS" "$RESULTS/datasets"
  if [ ! -f "$DATASETS/$n-medium-expert.hdf5" ]; then
    python -m gnc_brax.datasets make --env "$t" --out "$DATASETS" $MAKE $(behaviour "$t") 2>&1 \
      | tee "$RESULTS/datasets/$n.log"
  else echo "$t datasets: made earlier, kept"; fi
  for k in $KINDS random; do
    python -m gnc_brax.datasets info --json "$DATASETS/$n-$k.hdf5" > "$RESULTS/datasets/$n-$k.json"
  done
}

cell() {  # TASK KIND SETTING ALGO FLAGS...
  local t=$1 k=$2 s=$3 a=$4; shift 4
  local d="$RESULTS/cells/$s/$(name "$t")-$k/$a"
  [ -f "$d/summary.csv" ] && { echo "$s $t-$k $a: finished earlier, kept"; return; }
  mkdir -p "$(dirname "$d")"
  python train.py --offline "$DATASETS/$(name "$t")-$k.hdf5" --algo "$a" $(common "$t") "$@" --out "$d" \
    --overwrite 2>&1 | tee "$(dirname "$d")/$a.log" || [ "${PIPESTATUS[0]}" = 3 ]  # 3: diverged, counted
  prune "$d"
}

cells() {
  [ -d "$RESULTS/cells" ] || unpack
  for k in $KINDS; do
    for a in $ALGOS; do
      cell "$1" "$k" appendix-g "$a" $(appg "$a")
      [ "$a" = gnc-bc ] || cell "$1" "$k" own "$a" $(own "$a")
    done
  done
  tar czf "$RESULTS/cells.tar.gz" -C "$RESULTS" cells
}

unpack() { [ ! -f "$RESULTS/cells.tar.gz" ] || tar xzf "$RESULTS/cells.tar.gz" -C "$RESULTS"; }

table() {
  [ -d "$RESULTS/cells" ] || unpack
  python -m gnc_brax.offline_report "$RESULTS/cells" --out "$RESULTS" 2>&1 | tee "$RESULTS/table.log"
}

case "${1:-all}" in
  datasets) datasets "$2" ;;
  cells) cells "$2" ;;
  table) table ;;
  all) for t in $TASKS; do datasets "$t"; cells "$t"; done; table ;;
  *) echo "usage: bash bench/offline_suite.sh datasets TASK | cells TASK | table | all" >&2; exit 2 ;;
esac
