"""Throughput and start-up, side by side in one call: raw MJX stepping, our trainers, Brax's SAC.

    python bench/bench.py --env humanoid --num_envs 1024 --batch_size 512 \
        --grad_updates_per_step 8 --num_timesteps 3000000 --json $OUT/bench.json

Every number is measured in this process on this device; the table prints the ratios
ours/Brax and ours/raw-env.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def parse_algo(item: str):
    """``sac`` or ``sac:critic_layers=2+hidden_size=256``: an algo with TrainConfig overrides
    (e.g. Brax SAC's 2-layer critics, for a like-for-like row)."""
    name, _, rest = item.partition(":")
    extra = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in rest.split("+") if kv)}
    return name, extra


def time_ours(item: str, args) -> dict:
    """``ALGO:flat_adam=true`` times update_ops.flat_adam's variant (issue 27 part 4's fewer
    fusions: each network's Adam over one raveled vector), a timing variant, not a setting."""
    import contextlib
    from update_ops import flat_adam
    algo, extra = parse_algo(item)
    with flat_adam() if extra.pop("flat_adam", False) else contextlib.nullcontext():
        return _time_ours(item, algo, extra, args)


def _time_ours(item: str, algo: str, extra: dict, args) -> dict:
    import jax
    from gnc_brax.config import TrainConfig, make_hyper
    from gnc_brax.loop import make_train

    config = TrainConfig(env=args.env, algo=algo, num_envs=args.num_envs,
                         num_timesteps=args.num_timesteps, batch_size=args.batch_size,
                         grad_updates_per_step=args.grad_updates_per_step,
                         num_evals=args.num_evals, num_eval_envs=args.num_eval_envs,
                         buffer_size=args.buffer_size, learning_starts=args.learning_starts,
                         num_critics=2, normalize_obs=True,
                         **{**json.loads(args.ours_config), **extra})
    from gnc_brax.run.programs import Programs
    start = time.perf_counter()
    trainer = make_train(config)
    key, hyper = jax.random.PRNGKey(0), make_hyper(config.algo, {})
    programs = Programs(trainer, key, hyper, print_fn=lambda _: None)  # as train.py starts
    state = programs.get("prefill")(programs.get("init")(key, hyper))
    epoch = programs.get("train_epoch")
    jax.block_until_ready(state)
    startup = time.perf_counter() - start
    steps_per_epoch = trainer.schedule.steps_per_epoch * config.num_envs
    curve, times = [], []
    for _ in range(config.num_evals):
        t = time.perf_counter()
        state, m = epoch(programs.get("redraw_starts")(state))
        m = jax.device_get({**m, **programs.get("evaluate")(state)})
        times.append(time.perf_counter() - t)
        curve.append({"env_steps": int(m["env_steps"]), "wall_s": time.perf_counter() - start,
                      "eval_return": float(m["eval_return"])})
    steady = times[1:] if len(times) > 1 else times
    return {"name": f"ours-{item}", "startup_s": startup, "curve": curve,
            "compile_ready_s": dict(programs.seconds),
            "steady_sps": steps_per_epoch * len(steady) / sum(steady),
            "time_to_first_eval_s": curve[0]["wall_s"], "total_s": time.perf_counter() - start}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="humanoid")
    p.add_argument("--num_envs", type=int, default=1024)
    p.add_argument("--batch_size", type=int, default=512)
    p.add_argument("--grad_updates_per_step", type=int, default=8)
    p.add_argument("--num_timesteps", type=int, default=3_000_000)
    p.add_argument("--num_evals", type=int, default=6)
    p.add_argument("--num_eval_envs", type=int, default=128)
    p.add_argument("--buffer_size", type=int, default=1_000_000)
    p.add_argument("--learning_starts", type=int, default=8192)
    p.add_argument("--algos", default="sac,gnc",
                   help="comma-separated; ALGO:FIELD=V+FIELD=V overrides TrainConfig fields")
    p.add_argument("--ours_config", default="{}", help="JSON of extra TrainConfig fields")
    p.add_argument("--brax_timesteps", type=int, default=None,
                   help="Brax SAC's budget (default: --num_timesteps); 0 skips it")
    p.add_argument("--raw_steps", type=int, default=1000, help="0 skips the bare env's rate")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.brax_timesteps != 0 and args.num_evals < 3:  # before anything long starts
        p.error("--num_evals must be 3 or more while Brax's SAC runs: its steady rate is the span "
                "between two trained evaluations after the one at step 0 (or --brax_timesteps 0)")

    import jax
    from peers import brax_sac, raw_env_sps
    device = jax.devices()[0].device_kind
    results = {"device": device, "settings": vars(args), "runs": []}
    raw = raw_env_sps(args.env, args.num_envs, args.raw_steps) if args.raw_steps else None
    results["raw"] = raw
    print(f"device {device}", flush=True)
    if raw:
        print(f"raw MJX {args.env} x{args.num_envs}: {raw['steps_per_s']:.0f} steps/s",
              flush=True)

    def save():  # after every run, so a run cut off by a time limit keeps the earlier ones
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))

    # Brax first: the peer's row is the one every ratio needs.
    brax_steps = args.num_timesteps if args.brax_timesteps is None else args.brax_timesteps
    if brax_steps:
        b = brax_sac(args.env, args.num_envs, args.batch_size, args.grad_updates_per_step,
                     brax_steps, args.num_evals, max_replay_size=args.buffer_size,
                     min_replay_size=args.learning_starts, num_eval_envs=args.num_eval_envs)
        b["name"] = "brax-sac"
        results["runs"].append(b)
        save()
        print(f"brax-sac: {fmt(b['steady_sps'], '.0f')} steps/s, first eval {b['time_to_first_eval_s']:.1f}s, "
              f"curve {[(c['env_steps'], round(c['wall_s']), round(c['eval_return'])) for c in b['curve']]}",
              flush=True)
    for algo in args.algos.split(","):
        r = time_ours(algo, args)
        results["runs"].append(r)
        save()
        print(f"{r['name']}: {r['steady_sps']:.0f} steps/s, start-up {r['startup_s']:.1f}s, "
              f"curve {[(c['env_steps'], round(c['wall_s']), round(c['eval_return'])) for c in r['curve']]}",
              flush=True)
    brax = next((r for r in results["runs"] if r["name"] == "brax-sac" and r["steady_sps"]), None)
    print(f"\n{device}, {args.env}, {args.num_envs} envs, batch {args.batch_size}, "
          f"{args.grad_updates_per_step} updates/env step")
    print(f"{'run':<30} {'steps/s':>10} {'x brax':>7} {'x raw':>6} {'first eval s':>13}")
    if raw:
        print(f"{'raw-mjx':<30} {raw['steps_per_s']:>10.0f} {'':>7} {1.0:>6.2f}")
    for r in results["runs"]:
        if r["steady_sps"] is None:
            print(f"{r['name']:<30} {'-':>10} {'-':>7} {'-':>6} {r['time_to_first_eval_s']:>13.1f}")
            continue
        vs_brax = f"{r['steady_sps'] / brax['steady_sps']:.2f}" if brax else "-"  # not run
        vs_raw = f"{r['steady_sps'] / raw['steps_per_s']:.2f}" if raw else "-"
        print(f"{r['name']:<30} {r['steady_sps']:>10.0f} {vs_brax:>7} "
              f"{vs_raw:>6} {r['time_to_first_eval_s']:>13.1f}")
    save()


if __name__ == "__main__":
    main()
