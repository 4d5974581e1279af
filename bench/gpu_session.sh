#!/usr/bin/env bash
# The GPU measurements of BENCHMARKS.md, in parts that each fit one 10-minute device call.
#   bash bench/gpu_session.sh bench     # raw MJX, our sac and gnc, Brax SAC: humanoid, side by side
#   bash bench/gpu_session.sh graphs    # issue 27 part 4: our gnc, humanoid, 1M steps, under XLA's
#                                       # default command buffers, none, and with loops (WHILE) in
#   bash bench/gpu_session.sh fusions   # issue 27 part 4: our gnc, humanoid, 1M steps, beside the same
#                                       # update with each network's Adam over one raveled vector
#   bash bench/gpu_session.sh breakdown # where our gnc epoch's time goes (bench/breakdown.py);
#                                       # TASK=hopper RUNS=10: and over a 10-run sweep, side by side
#   bash bench/gpu_session.sh humanoid  # our gnc, humanoid, 20M steps via train.py; then a resume
#                                       # (STEPS=10000000 EVALS=10 for a shorter call)
#   bash bench/gpu_session.sh mainjob   # issue 27 part 3: `train.py --env humanoid --num_envs 1024`
#                                       # as typed, cold; then resumed toward 20M steps (UNTIL)
#   bash bench/gpu_session.sh hopper    # our gnc, hopper, 5M steps via train.py
#   bash bench/gpu_session.sh sweep     # 8 hopper seeds in one program against one run
#   bash bench/gpu_session.sh offline   # updates/s of each offline algorithm at its defaults
#                                       # (a 1e6-row hopper dataset of random actions)
#   TASK=hopper bash bench/gpu_session.sh compare  # issue 27 parts 1-2: one run, then the
#                                       # 10-run sweep beta=0,0.05 x 5 seeds (gnc_brax.compare), same settings (STEPS);
#                                       # ALGOS=td3,ddpg: part 1's baselines added to the kept cells
#   bash bench/gpu_session.sh startup   # issue 27 part 5: humanoid start-up cold, warm, cold without
#                                       # GPU autotuning; init's parts compiled alone
#   bash bench/gpu_session.sh dmc       # Playground's CheetahRun and WalkerWalk: raw MJX, Brax SAC
#                                       # on Playground's wrapper, our gnc and sac, side by side
#   bash bench/gpu_session.sh warp      # issue 51 part 5: our gnc's training steps/s on MJX's JAX
#                                       # implementation and on Warp, side by side in one process,
#                                       # humanoid and hopper (TASKS) at 1024 and 8192 envs (SIZES);
#                                       # needs warp-lang (bench/warp_device.sh). With it installed,
#                                       # `mainjob` is the main job on Warp (--impl auto)
#   bash bench/gpu_session.sh gather    # issue 51 part 5 ("rest"): the epoch with replay sampling as
#                                       # one plain gather and as the vmapped one it replaced, side
#                                       # by side (bench/replay_gather.py), humanoid then hopper (TASKS)
#   bash bench/gpu_session.sh presets   # issue 51 part 4: hopper (TASK) at its own solver settings
#                                       # and at Playground's (4, 10), 5 seeds each to STEPS (5M),
#                                       # returns and steps/s side by side (bench/solver_presets.py)
#   bash bench/gpu_session.sh physics   # issue 51: raw MJX steps/s, jax against warp, humanoid and
#                                       # hopper at 1024 and 8192 worlds, under each of SOLVERS
#                                       # (brax cg xml: bench/physics_settings.py); needs warp-lang
#   bash bench/gpu_session.sh profile   # issue 51 part 5: one humanoid epoch traced, device time by
#                                       # op and idle time (bench/epoch_profile.py), IMPLS (jax warp)
#   bash bench/gpu_session.sh mechanism # the 5M-step humanoid (TASK) gnc beta=0,0.05 x 5 seeds at the
#                                       # brief's settings, --mechanism_metrics true; the cell's records
#   bash bench/gpu_session.sh ratio     # Algorithm 1's update ratio: gnc beta=0,0.05 x 5 seeds, 32
#                                       # envs x 32 updates per step, to STEPS (300000), TASK (hopper),
#                                       # --mechanism_metrics true; the cell's records, no parameters;
#                                       # RESUME=1 (the next call, warm) continues it toward STEPS
# Logs and JSON go to $OUT (default ./gpu_out). Settings are the brief's: 1024 envs, batch 512,
# 8 updates per env step.
set -uo pipefail
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
BAR="--num_envs 1024 --batch_size 512 --grad_updates_per_step 8"
# $XLA_FLAGS with $1 added, never a lone " " (XLA reads that as a file of flags and aborts).
xla_flags() { echo "${XLA_FLAGS:-}${XLA_FLAGS:+${1:+ }}$1"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/card.txt"
case "${1:-bench}" in
  bench)
    timeout 540 python bench/bench.py --env humanoid $BAR --num_timesteps 1500000 --num_evals 3 \
      --algos gnc,sac,sac:critic_layers=2 --json "$OUT/bench_humanoid.json" 2>&1 | grep -v Warning | tee "$OUT/bench.log" ;;
  graphs)
    # CUDA graphs: the update loop is a scan (an HLO while); XLA puts loops into command buffers
    # only when WHILE and CONDITIONAL are named. Each setting a fresh process, cold compile.
    for cb in default none loops; do
      case $cb in
        default) F="" ;;
        none) F="--xla_gpu_enable_command_buffer=" ;;
        loops) F="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL" ;;
      esac
      XLA_FLAGS="$(xla_flags "$F")" timeout 170 python bench/bench.py --env humanoid $BAR \
        --num_timesteps 1000000 --num_evals 2 --algos gnc --brax_timesteps 0 --raw_steps 0 --json "$OUT/graphs_$cb.json" 2>&1 \
        | grep -v Warning | tee "$OUT/graphs_$cb.log"
    done ;;
  fusions)
    # Part 4's other lever, fewer fusions: each network's Adam over one raveled vector
    # (bench/update_ops.py's flat_adam, a timing variant of the same arithmetic) beside the
    # real update, humanoid, side by side in one process, cold compiles.
    timeout 540 python bench/bench.py --env humanoid $BAR --num_timesteps 1000000 --num_evals 2 \
      --algos gnc,gnc:flat_adam=true --brax_timesteps 0 --raw_steps 0 --json "$OUT/fusions.json" \
      2>&1 | grep -v Warning | tee "$OUT/fusions.log" ;;
  breakdown)
    # TASK=hopper RUNS=10: also each stage vmapped over 10 runs, as part 1's sweep is (part 2)
    timeout 540 python bench/breakdown.py --env ${TASK:-humanoid} $BAR --algo gnc --runs ${RUNS:-1} \
      --json "$OUT/breakdown_gnc_${TASK:-humanoid}_x${RUNS:-1}.json" 2>&1 | grep -v Warning \
      | tee "$OUT/breakdown_${TASK:-humanoid}_x${RUNS:-1}.log" ;;
  humanoid)
    # Cold start (an empty compile cache), 20M steps at the default checkpoint schedule; then a
    # resume that raises the budget by one epoch: restore seconds and size, warm-cache start-up.
    # Run folders stay outside $OUT (a checkpoint is ~1.9 GiB); their logs come back.
    R=/tmp/runs; rm -rf $R /tmp/xla_cache; mkdir -p $R
    timeout 330 python train.py --env humanoid --algo gnc $BAR --num_timesteps ${STEPS:-20000000} \
      --num_evals ${EVALS:-20} --out $R/humanoid_gnc --compile_cache /tmp/xla_cache 2>&1 | tee "$OUT/humanoid.log"
    cp $R/humanoid_gnc/metrics.jsonl "$OUT/humanoid_metrics.jsonl"
    timeout 100 python train.py --resume $R/humanoid_gnc --num_timesteps $(( ${STEPS:-20000000} / ${EVALS:-20} * (${EVALS:-20} + 1) )) \
      --compile_cache /tmp/xla_cache 2>&1 | tee "$OUT/humanoid_resume.log"
    du -sh $R/humanoid_gnc/checkpoints/* 2>&1 | tee -a "$OUT/humanoid_resume.log" ;;
  mainjob)
    # Part 3: the main job exactly as a user types it (5M steps, every default; its folder is
    # the default runs/humanoid-gnc-TIME), cold: an empty compile cache. Then the same run
    # resumed with its budget raised to UNTIL (default 20M) for the rest of TOTAL_S; a timeout's
    # SIGTERM checkpoints and stops it. metrics.jsonl comes back after each. FLAGS (say
    # "--batch_size 1024 --grad_updates_per_step 2", FastTD3's direction) measures an
    # alternative to the defaults the same way, where part 3 asks for one.
    TASK=${TASK:-humanoid}; ENVS=${ENVS:-1024}  # for a CPU smoke (TASK=point_mass ENVS=16)
    rm -rf runs/$TASK-gnc-* /tmp/xla_main; date -u +%FT%TZ | tee "$OUT/date.txt"
    GNC_BRAX_COMPILE_CACHE=/tmp/xla_main timeout ${MAIN_S:-300} python train.py --env $TASK \
      --num_envs $ENVS ${FLAGS:-} 2>&1 | tee "$OUT/mainjob.log"
    D=$(ls -d runs/$TASK-gnc-* | head -1); cp $D/metrics.jsonl "$OUT/mainjob_metrics.jsonl"
    LEFT=$(( ${TOTAL_S:-540} - SECONDS ))  # the script's seconds so far; timeout 0 never stops
    [ $LEFT -gt 30 ] && GNC_BRAX_COMPILE_CACHE=/tmp/xla_main timeout $LEFT python train.py \
      --resume $D --num_timesteps ${UNTIL:-20000000} 2>&1 | tee "$OUT/mainjob_resume.log"
    cp $D/metrics.jsonl "$OUT/mainjob_resume_metrics.jsonl"; cp $D/config.json "$OUT/mainjob_config.json" ;;
  hopper)
    timeout 300 python train.py --env hopper --algo gnc $BAR --num_timesteps 5000000 \
      --num_evals 10 --out /tmp/hopper_gnc --compile_cache "" 2>&1 | tee "$OUT/hopper.log" ;;
  sweep)
    timeout 540 python bench/sweep_bench.py --env hopper --num_envs 1024 --runs 8 \
      --num_timesteps 1000000 2>&1 | tee "$OUT/sweep.log" ;;
  compare)
    # Part 2's peer first (one run, beta 0.05, seed 0), then part 1's cell: the 10-run sweep of the
    # same settings as one program. Cold compile for both; run folders outside $OUT, their
    # metrics and configs come back as one tarball. ALGOS=td3,ddpg (later calls): those cells
    # only, added to the cells kept in measurements/compare/TASK-STEPS (the tarball of an earlier
    # call, unpacked and committed there), so the table holds every row; no single-run peer.
    T=${TASK:-hopper}; S=${STEPS:-5000000}; A=${ALGOS:-gnc}; R=/tmp/cmp; rm -rf $R; mkdir -p $R
    K=measurements/compare/$T-$S
    date -u +%FT%TZ | tee "$OUT/date.txt"
    if [ "$A" = gnc ]; then
      timeout ${SINGLE_S:-150} python train.py --env $T --algo gnc --beta 0.05 --seed 0 --num_envs 1024 \
        --num_timesteps $S --num_evals 10 --out $R/single --compile_cache "" 2>&1 | tee "$OUT/${T}_single.log"
      tar czf "$OUT/${T}_single.tgz" --exclude checkpoints --exclude '*.msgpack' -C $R single
    fi
    if [ -d "$K" ]; then cp -r "$K" $R/compare; fi
    # gnc is always named: the folder's settings include the sweep only gnc reads (its cell kept)
    [ "$A" = gnc ] && CA=gnc || CA=gnc,$A
    timeout ${SWEEP_S:-390} python -m gnc_brax.compare --envs $T --algos $CA --sweep beta=0,0.05 \
      --seeds 5 --num_timesteps $S --out $R/compare --flags "--num_envs 1024 --num_evals 10" \
      2>&1 | tee "$OUT/${T}_${A//,/_}_sweep.log"
    tar czf "$OUT/${T}_${A//,/_}_sweep.tgz" --exclude checkpoints --exclude '*.msgpack' -C $R compare
    if [ "$A" = gnc ]; then  # part 2: the sweep's wall time against the one run's
      python bench/sweep_cost.py $R/single $R/compare/cells/$T/gnc --json "$OUT/${T}_sweep_cost.json" \
        2>&1 | tee "$OUT/${T}_sweep_cost.log"
    fi ;;
  startup)
    # Part 5 on the GPU: the main job's start-up ("training starts Ns after launch": build,
    # trace, compile and prefill), cold into an empty persistent cache, then warm from it, then
    # cold with XLA's GPU autotuning off (GEMM algorithm search is part of a cold compile); then
    # init's parts, each compiled alone. 200K steps, one evaluation: the programs of the main
    # job but a short epoch.
    # TASK, ENVS and STEPS exist for a CPU smoke of this part (TASK=point_mass ENVS=16).
    TASK=${TASK:-humanoid}; ENVS=${ENVS:-1024}; STEPS=${STEPS:-200000}
    rm -rf /tmp/xla_su /tmp/su_cold /tmp/su_warm /tmp/su_noautotune
    for run in cold warm noautotune; do
      F=""; C=/tmp/xla_su
      [ $run = noautotune ] && F="--xla_gpu_autotune_level=0" && C=""
      XLA_FLAGS="$(xla_flags "$F")" timeout 170 python train.py --env $TASK --num_envs $ENVS \
        --num_timesteps $STEPS --num_evals 1 --out /tmp/su_$run --compile_cache "$C" 2>&1 \
        | tee "$OUT/startup_$run.log"
    done
    timeout 200 python bench/init_compile.py $TASK --num_envs $ENVS --parts \
      --json "$OUT/init_parts_${TASK}_$ENVS.json" 2>&1 | grep -v Warning | tee "$OUT/init_parts.log" ;;
  dmc)
    # Brax SAC at Playground's own DM Control settings' batch and update ratio, on its own env
    # wrapper (bench/peers.py), beside ours; 1024 envs as the issue asks.
    for task in CheetahRun WalkerWalk; do
      timeout 270 python bench/bench.py --env dmc/$task $BAR --num_timesteps 1000000 \
        --num_evals 3 --algos gnc,sac --json "$OUT/bench_dmc_$task.json" 2>&1 | grep -v Warning \
        | tee "$OUT/bench_dmc_$task.log"
    done ;;
  warp)
    date -u +%FT%TZ | tee "$OUT/date.txt"
    for T in ${TASKS:-humanoid hopper}; do
      for N in ${SIZES:-1024 8192}; do
        timeout ${EACH_S:-200} python bench/bench.py --env $T --num_envs $N --batch_size 512 \
          --grad_updates_per_step 8 --num_timesteps ${STEPS:-$((N * 400))} --num_evals 3 \
          --algos 'gnc:impl="jax",gnc:impl="warp"' --brax_timesteps 0 --raw_steps 0 \
          --json "$OUT/warp_${T}_$N.json" 2>&1 | grep -v -E "Warning|^Module " \
          | tee -a "$OUT/warp_bench.log"
      done
    done ;;
  gather)
    for T in ${TASKS:-humanoid hopper}; do
      timeout ${EACH_S:-270} python bench/replay_gather.py --env $T $BAR \
        --json "$OUT/replay_gather_$T.json" 2>&1 | grep -v -E "Warning|^Module " \
        | tee -a "$OUT/replay_gather.log"
    done ;;
  physics)
    date -u +%FT%TZ | tee "$OUT/date.txt"
    for S in ${SOLVERS:-brax cg xml}; do
      SOLVER=$S MODELS=${MODELS:-humanoid,hopper} timeout ${EACH_S:-180} python \
        bench/physics_settings.py 1024 8192 2>&1 | grep -E "nworld|^[a-z0-9_]+ solver " \
        | tee -a "$OUT/physics_settings.log"
    done ;;
  profile)
    for I in ${IMPLS:-jax warp}; do
      timeout ${EACH_S:-280} python bench/epoch_profile.py --env ${TASK:-humanoid} $BAR \
        --config "{\"impl\": \"$I\"}" --json "$OUT/epoch_profile_$I.json" 2>&1 \
        | grep -v -E "Warning|^Module " | tee -a "$OUT/epoch_profile.log"
    done ;;
  mechanism)
    D=/tmp/mechanism_${TASK:-humanoid}
    date -u +%FT%TZ | tee "$OUT/date.txt"
    timeout ${EACH_S:-560} python train.py --env ${TASK:-humanoid} --algo gnc --sweep beta=0,0.05 \
      --seeds 5 $BAR --num_timesteps ${STEPS:-5000000} --num_evals 10 --mechanism_metrics true \
      --impl ${IMPL:-jax} --out $D --overwrite 2>&1 | grep -v -E -i "warn|^Module " \
      | tee "$OUT/mechanism_${TASK:-humanoid}.log"
    find $D -name checkpoints -type d -prune -exec rm -rf {} +
    find $D \( -name params.msgpack -o -name .lock \) -delete
    python -m gnc_brax.mechanism_report $D --out $D > /dev/null
    tar czf "$OUT/mechanism_${TASK:-humanoid}.tgz" -C /tmp "mechanism_${TASK:-humanoid}" ;;
  ratio)
    # The folder lives under runs/ (ignored) so that a warm machine keeps it for the next call:
    # past one call's length (10^6 steps is ~17 min of hopper on an H100), RESUME=1 continues it.
    # A checkpoint after every epoch: timeout's SIGTERM, more than STOP_WAIT_S (20 s) before the
    # epoch's end, stops at once with the last checkpoint (walker2d, 2026-12-25: epochs 3-4 lost
    # under the 10-minute schedule); nearer, it waits for the end, which EACH_S + 150 s must hold.
    T=${TASK:-hopper}; D=runs/ratio_$T
    date -u +%FT%TZ | tee -a "$OUT/date.txt"
    if [ -n "${RESUME:-}" ]; then RUN="--resume $D"; else RUN="--env $T --algo gnc \
      --sweep beta=0,0.05 --seeds 5 --num_envs 32 --grad_updates_per_step 32 \
      --num_timesteps ${STEPS:-300000} --num_evals ${EVALS:-6} --mechanism_metrics true \
      --checkpoint_every 1 --out $D --overwrite"; fi
    timeout -k 150 ${EACH_S:-400} python train.py $RUN 2>&1 | grep -v -E -i "warn|^Module " \
      | tee -a "$OUT/ratio_$T.log"
    python -m gnc_brax.mechanism_report $D --out $D > /dev/null
    tar czf "$OUT/ratio_$T.tgz" --exclude=checkpoints --exclude=params.msgpack --exclude=.lock \
      -C runs "ratio_$T" ;;
  presets)
    timeout ${EACH_S:-560} python bench/solver_presets.py --env ${TASK:-hopper} \
      --num_timesteps ${STEPS:-5000000} --impl ${IMPL:-auto} --json "$OUT/presets_${TASK:-hopper}.json" \
      2>&1 | grep -v -E "Warning|warn" | tee "$OUT/presets.log" ;;
  offline)
    timeout 150 python -m gnc_brax.datasets make --env hopper --kind random --size 1000000 \
      --out /tmp/ds --overwrite 2>&1 | tee "$OUT/offline_make.log"
    for algo in gnc-bc td3-bc iql bcq; do
      timeout 90 python train.py --offline /tmp/ds/hopper-random.hdf5 --algo $algo \
        --num_updates 40000 --eval_every 10000 --out /tmp/off_$algo --overwrite \
        --compile_cache "" 2>&1 | tee "$OUT/offline_$algo.log"
      cp /tmp/off_$algo/metrics.jsonl "$OUT/offline_${algo}_metrics.jsonl" 2>/dev/null
    done ;;
esac
