"""Start-up: seconds from launch to the first training step, cold and with a warm cache.

    python bench/startup.py --env humanoid --num_envs 1024 --batch_size 512 \\
        --grad_updates_per_step 8 --json $OUT/startup.json

Each measurement is a fresh process (nothing cached in memory):
  sequential  the old start-up: init, prefill, then the epoch with the evaluation inside it,
              each compiled in turn;
  parallel    ``gnc_brax.run.programs``: the programs compile side by side, training starts
              when init, prefill and the training epoch are ready;
  warm_cache  ``parallel`` again with the persistent compilation cache the first run filled.
Per program it prints the seconds to trace and to compile (compile seconds overlap in the
parallel modes).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


SETTINGS = ("env", "algo", "num_envs", "batch_size", "grad_updates_per_step", "num_timesteps",
            "num_evals", "buffer_size")


def child(args) -> dict:
    launched = time.perf_counter()
    import jax
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from gnc_brax.config import TrainConfig, make_hyper
    from gnc_brax.loop import make_train
    config = TrainConfig(env=args.env, algo=args.algo, num_envs=args.num_envs,
                         batch_size=args.batch_size,
                         grad_updates_per_step=args.grad_updates_per_step,
                         num_timesteps=args.num_timesteps, num_evals=args.num_evals,
                         buffer_size=args.buffer_size)
    out = {"mode": args.mode, "import_s": time.perf_counter() - launched}
    t = time.perf_counter()
    trainer = make_train(config)
    out["make_train_s"] = time.perf_counter() - t
    key, hyper = jax.random.PRNGKey(0), make_hyper(config.algo, {})
    if args.mode == "sequential":
        stages = {}
        t = time.perf_counter()
        init = jax.jit(trainer.init).lower(key, hyper)
        stages["init_trace"] = time.perf_counter() - t
        t = time.perf_counter()
        init = init.compile()
        stages["init_compile"] = time.perf_counter() - t
        state = init(key, hyper)
        prefill = jax.jit(trainer.prefill, donate_argnums=0)
        t = time.perf_counter()
        lowered = prefill.lower(state)
        stages["prefill_trace"] = time.perf_counter() - t
        t = time.perf_counter()
        state = lowered.compile()(state)
        stages["prefill_compile"] = time.perf_counter() - t  # the prefill's run included
        t = time.perf_counter()
        lowered = jax.jit(trainer.epoch, donate_argnums=0).lower(state)
        stages["epoch_trace"] = time.perf_counter() - t
        t = time.perf_counter()
        epoch = lowered.compile()
        stages["epoch_compile"] = time.perf_counter() - t
        jax.block_until_ready(state)
        out["stages"] = stages
    else:
        from gnc_brax.run.programs import Programs
        programs = Programs(trainer, key, hyper, print_fn=lambda _: None)
        state = programs.get("prefill")(programs.get("init")(key, hyper))
        state = programs.get("redraw_starts")(state)
        epoch = programs.get("train_epoch")
        jax.block_until_ready(state)
        out["to_first_step_s"] = time.perf_counter() - launched
        programs.get("evaluate")
        out["stages"] = {f"{k}_ready": v for k, v in programs.seconds.items()}
    out.setdefault("to_first_step_s", time.perf_counter() - launched)
    out["all_compiled_s"] = time.perf_counter() - launched
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="hopper")
    p.add_argument("--algo", default="gnc")
    p.add_argument("--num_envs", type=int, default=64)
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument("--grad_updates_per_step", type=int, default=8)
    p.add_argument("--num_timesteps", type=int, default=5_000_000)
    p.add_argument("--num_evals", type=int, default=20)
    p.add_argument("--buffer_size", type=int, default=100_000)
    p.add_argument("--modes", default="sequential,parallel,warm_cache")
    p.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    p.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.mode:
        print("RESULT " + json.dumps(child(args)), flush=True)
        return
    cache = tempfile.mkdtemp(prefix="startup_cache_")
    results = {"settings": vars(args), "runs": []}
    for mode in args.modes.split(","):
        flags = [f"--{k}={getattr(args, k)}" for k in SETTINGS]
        extra = ["--mode", "parallel" if mode == "warm_cache" else mode]
        if mode in ("parallel", "warm_cache"):
            extra += ["--cache", cache]  # the parallel run fills it, warm_cache reads it
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, *flags, *extra], capture_output=True,
                              text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        line = next((l for l in proc.stdout.splitlines() if l.startswith("RESULT ")), None)
        if line is None:
            print(f"{mode}: failed\n{proc.stderr[-2000:]}", flush=True)
            continue
        r = json.loads(line[len("RESULT "):])
        r["mode"], r["process_s"] = mode, time.perf_counter() - t
        results["runs"].append(r)
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items())
        print(f"{mode:>10}: first training step {r['to_first_step_s']:.1f}s after launch, all "
              f"compiled {r['all_compiled_s']:.1f}s (import {r['import_s']:.1f}, make_train "
              f"{r['make_train_s']:.1f}; {stages})", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
