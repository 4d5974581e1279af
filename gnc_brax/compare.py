"""The paper's online comparison as one rerunnable command.

    python -m gnc_brax.compare --envs hopper,halfcheetah --algos gnc,gnc-vp,gnc-pr,sac,td3,ddpg \
        --seeds 5 --num_timesteps 1000000 --out results/online

For each (env, algo) cell the seeds run vmapped in one program (``gnc_brax.sweep``). The folder
gets ``table.md`` / ``table.csv`` (final eval return, mean ± 95% CI over seeds, the best per env
in bold), ``curves_ENV.png`` (one line per algo with a confidence band), and each cell's configs
and metrics under ``cells/ENV/ALGO``. Run again with the same folder to resume: finished cells
are kept.
"""
import csv
import sys
from pathlib import Path
from typing import List

import numpy as np

from gnc_brax import runlog, stats
from gnc_brax.config import ALGOS, ConfigError
from gnc_brax.errors import one_line


def parse_args(argv: List[str]):
    from gnc_brax.cli import OneLineParser, parse_int
    p = OneLineParser(prog="python -m gnc_brax.compare", description=__doc__.split("\n")[0])
    p.add_argument("--envs", required=True, help="comma-separated env names")
    p.add_argument("--algos", default=",".join(ALGOS), help="comma-separated algos")
    p.add_argument("--seeds", type=parse_int, default=5, help="seeds per cell")
    p.add_argument("--num_timesteps", type=parse_int, default=None,
                   help="env steps per run [default: each env's own]")
    p.add_argument("--out", default="results/online", help="results folder")
    p.add_argument("--flags", default="",
                   help="extra train.py flags for every cell, e.g. '--num_envs 512'")
    return p.parse_args(argv)


def cell_argv(env: str, algo: str, args) -> List[str]:
    argv = ["--env", env, "--algo", algo, "--seeds", str(args.seeds)]
    if args.num_timesteps:
        argv += ["--num_timesteps", str(args.num_timesteps)]
    return argv + args.flags.split()


def run_cell(env: str, algo: str, args, cell_dir: Path, print_fn) -> None:
    from gnc_brax.cli import parse
    from gnc_brax.sweep import run_sweep
    parsed, config, hyper, _ = parse(cell_argv(env, algo, args))
    run_sweep(config, hyper, [], parsed.seeds, cell_dir, overwrite=True, print_fn=print_fn,
              runs_per_batch=parsed.runs_per_batch)


def collect(out: Path, envs, algos):
    """Per (env, algo): final returns over all seeds (a diverged seed scores its last finite
    evaluation), how many diverged, and the curves, from the runs' folders."""
    from gnc_brax.batches import run_status
    cells = {}
    for env in envs:
        for algo in algos:
            run_dirs = sorted((out / "cells" / env / algo / "runs").iterdir())
            metrics = [runlog.read_metrics(d) for d in run_dirs]
            longest = max(metrics, key=len)
            cells[env, algo] = {
                "final": [stats.run_score(m) for m in metrics],
                "diverged": sum(run_status(d).get("status") == "diverged" for d in run_dirs),
                "x": [line["env_steps"] for line in longest],
                "curves": [stats.padded_curve(m, len(longest)) for m in metrics]}
    return cells


def write_tables(out: Path, envs, algos, cells) -> str:
    rows = []
    lines = ["| algo | " + " | ".join(envs) + " |", "|---|" + "---|" * len(envs)]
    summary = {(e, a): stats.mean_ci(cells[e, a]["final"]) for e in envs for a in algos}
    best = {e: max(algos, key=lambda a: np.nan_to_num(summary[e, a]["mean"], nan=-np.inf))
            for e in envs}
    for algo in algos:
        cols = []
        for env in envs:
            s = summary[env, algo]
            lost = cells[env, algo]["diverged"]
            text = f"{s['mean']:.1f} ± {s['ci95']:.1f}"
            text = f"**{text}**" if best[env] == algo else text
            cols.append(text + (f" ({lost}/{s['n']} diverged)" if lost else ""))
            rows.append({"env": env, "algo": algo, "seeds": s["n"], "diverged": lost,
                         "mean": s["mean"], "std": s["std"], "ci95": s["ci95"]})
        lines.append(f"| {algo} | " + " | ".join(cols) + " |")
    with open(out / "table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["env", "algo", "seeds", "diverged", "mean", "std",
                                               "ci95"])
        writer.writeheader()
        writer.writerows(rows)
    table = "\n".join(lines) + "\n"
    (out / "table.md").write_text(
        "Final eval return, mean ± 95% CI over all seeds (best per env in bold); a diverged "
        "seed is scored as its last finite evaluation and counted.\n\n" + table)
    return table


def main(argv=None, print_fn=print) -> int:
    try:
        args = parse_args(sys.argv[1:] if argv is None else argv)
        from envs import get_spec, UnknownEnvError
        envs = [e for e in args.envs.split(",") if e]
        algos = [a for a in args.algos.split(",") if a]
        for env in envs:
            try:
                get_spec(env)
            except UnknownEnvError as e:
                raise ConfigError(str(e)) from None
        for algo in algos:
            if algo not in ALGOS:
                raise ConfigError(f"unknown algo {algo!r}; available: {', '.join(ALGOS)}")
        if args.seeds <= 0:
            raise ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
        from gnc_brax.cli import parse
        for env in envs:  # every cell's flags are checked before anything runs
            for algo in algos:
                parse(cell_argv(env, algo, args))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        runlog.write_json(out / "compare.json", {"argv": argv if argv is not None else sys.argv,
                                                 "envs": envs, "algos": algos,
                                                 "seeds": args.seeds,
                                                 "num_timesteps": args.num_timesteps,
                                                 "flags": args.flags})
        for env in envs:
            for algo in algos:
                cell_dir = out / "cells" / env / algo
                if runlog.is_finished(cell_dir):
                    print_fn(f"{env}/{algo}: finished earlier, kept")
                    continue
                print_fn(f"{env}/{algo}: {args.seeds} seeds")
                run_cell(env, algo, args, cell_dir, print_fn)
        cells = collect(out, envs, algos)
        print_fn(write_tables(out, envs, algos, cells))
        for env in envs:
            stats.plot_curves(out / f"curves_{env}.png",
                              {a: {"x": cells[env, a]["x"], "runs": cells[env, a]["curves"]}
                               for a in algos}, f"{env}: eval return")
        print_fn(f"results in {out}")
        lost = {k: c["diverged"] for k, c in cells.items() if c["diverged"]}
        if lost:  # as train.py's sweeps: 3 when a run diverged
            print("compare: diverged runs in " + ", ".join(
                f"{e}/{a} ({n})" for (e, a), n in lost.items()), file=sys.stderr)
            return 3
        return 0
    except ConfigError as e:
        print(f"compare: error: {one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    from gnc_brax import interrupts
    interrupts.install("compare")
    interrupts.keeping("finished cells are kept; the same command runs the others again")
    sys.exit(interrupts.finish(main()))
