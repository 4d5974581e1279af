"""The cost of a sweep as a multiple of one run, in one call on one card.

    python bench/sweep_bench.py --env hopper --num_envs 1024 --runs 8 --num_timesteps 1000000

Times one run and a sweep of ``--runs`` seeds of the same settings, each as one vmapped program
(``gnc_brax.sweeps``), and prints the ratio of wall times (total, and steady per epoch).
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def timed_sweep(config, hyper, runs: int, out: Path) -> dict:
    from gnc_brax.records import runlog
    from gnc_brax.sweeps import run_sweep
    start = time.perf_counter()
    run_sweep(config, hyper, [], runs, out, print_fn=lambda line: print(line, flush=True))
    total = time.perf_counter() - start
    metrics = runlog.read_metrics(next((out / "runs").iterdir()))
    steady = [m["epoch_s"] for m in metrics[1:]] or [metrics[0]["epoch_s"]]
    return {"runs": runs, "total_s": total, "steady_epoch_s": sum(steady) / len(steady),
            "final_returns": [runlog.read_metrics(d)[-1]["eval_return"]
                              for d in sorted((out / "runs").iterdir())]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="hopper")
    p.add_argument("--algo", default="gnc")
    p.add_argument("--num_envs", type=int, default=1024)
    p.add_argument("--num_timesteps", type=int, default=1_000_000)
    p.add_argument("--num_evals", type=int, default=5)
    p.add_argument("--buffer_size", type=int, default=1_000_000)
    p.add_argument("--learning_starts", type=int, default=8192)
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    import jax
    from gnc_brax.config import TrainConfig, default_hyper
    config = TrainConfig(env=args.env, algo=args.algo, num_envs=args.num_envs,
                         num_timesteps=args.num_timesteps, num_evals=args.num_evals,
                         buffer_size=args.buffer_size, learning_starts=args.learning_starts)
    tmp = Path(tempfile.mkdtemp())
    one = timed_sweep(config, default_hyper(args.algo), 1, tmp / "one")
    many = timed_sweep(config, default_hyper(args.algo), args.runs, tmp / "many")
    result = {"device": jax.devices()[0].device_kind, "settings": vars(args), "one": one,
              "sweep": many, "total_ratio": many["total_s"] / one["total_s"],
              "steady_ratio": many["steady_epoch_s"] / one["steady_epoch_s"]}
    print(f"\n{result['device']}: {args.runs} runs of {args.algo} on {args.env} "
          f"({args.num_envs} envs each) cost {result['total_ratio']:.2f}x one run in wall time "
          f"(compile included), {result['steady_ratio']:.2f}x per steady epoch")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
