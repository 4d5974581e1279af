"""The paper's online comparison (Fig. 2) as one rerunnable command.

    python -m gnc_brax.compare --envs hopper,walker2d --algos gnc,td3,ddpg \
        --sweep beta=0,0.05 --seeds 5 --num_timesteps 3000000 --out measurements/compare

For each (env, algo) cell the seeds run vmapped in one program (``gnc_brax.sweeps``); with
``--sweep`` an algo that reads the swept values runs them in the same program (``beta=0`` is
SAC in our loop, bit for bit), one table row per value. Each env gets a table (mean, 95% CI,
std, range and best over seeds, diverged seeds counted, never dropped) and the paper's claim
stated as held, not held or not distinguishable at the seeds run (``gnc_brax/verdict.py``).
``table.md``/``table.csv``, ``curves_ENV.png`` and each cell's runs under ``cells/ENV/ALGO``.
Run it again with the same folder and settings to resume: finished cells are kept, a cell cut
short continues from its checkpoint; other settings for the same folder are refused.
"""
import os
import shlex
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np

from gnc_brax import stats, verdict
from gnc_brax.records import manifest, runlog, checkpoint, schemas
from gnc_brax.config import ALGOS, ConfigError, default_hyper
from gnc_brax.errors import one_line
from gnc_brax.run.driver import Interrupted
from gnc_brax.cli import OneLineParser, parse_int, parse
from gnc_brax.axes import exact_text
from gnc_brax.sweeps import run_sweep
from gnc_brax.records.members import run_status
from gnc_brax.records.resumed import resumed
from envs import get_spec, UnknownEnvError
from envs.registry import named

SETTINGS = ("seeds", "num_timesteps", "flags", "sweep")  # what a folder's cells were run with
CLAIMED = "gnc"  # the row whose claim is checked: gnc at its own (Table 1's) traced values


def parse_args(argv: List[str]):
    p = OneLineParser(prog="python -m gnc_brax.compare", description=__doc__.split("\n")[0])
    p.add_argument("--envs", required=True, help="comma-separated env names (required)")
    p.add_argument("--algos", default=",".join(ALGOS),
                   help=f"comma-separated algos [default: {','.join(ALGOS)}]")
    p.add_argument("--seeds", type=parse_int, default=5, help="seeds per cell [default: 5]")
    p.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2",
                   help="traced values run in the same program by the algos that read NAME "
                        "(repeatable), one row each; other algos run their defaults "
                        "[default: none]")
    p.add_argument("--num_timesteps", type=parse_int, default=None,
                   help="env steps per run [default: each env's own]")
    p.add_argument("--out", default="results/online", help="results folder "
                                                           "[default: results/online]")
    p.add_argument("--flags", default="",
                   help="extra train.py flags for every cell, e.g. '--num_envs 512' "
                        "[default: none]")
    return p.parse_args(argv)


def swept_by(algo: str, sweep: List[str]) -> List[str]:
    """The ``--sweep`` items ``algo`` reads (all or none: a grid is the algo's whole grid)."""
    names = [item.partition("=")[0].strip() for item in sweep]
    return sweep if sweep and all(n in default_hyper(algo) for n in names) else []


def cell_argv(env: str, algo: str, args) -> List[str]:
    argv = ["--env", env, "--algo", algo, "--seeds", str(args.seeds)]
    for item in swept_by(algo, args.sweep):
        argv += ["--sweep", item]
    if args.num_timesteps:
        argv += ["--num_timesteps", str(args.num_timesteps)]
    try:
        return argv + shlex.split(args.flags)
    except ValueError as e:  # an unclosed quote
        raise ConfigError(f"--flags {args.flags!r}: {str(e).lower()}") from None


def run_cell(env: str, algo: str, args, cell_dir: Path, print_fn) -> None:
    if (cell_dir / runlog.CONFIG).exists() and checkpoint.latest(cell_dir) is not None:
        r = resumed(cell_dir)
        config, hyper, checkpoints = r.config, r.hyper, r.checkpoints
        axes, seeds, per_batch = r.axes, r.seeds, r.runs_per_batch
        print_fn(f"{env}/{algo}: resuming from its checkpoint")
        run_sweep(config, hyper, axes, seeds, cell_dir, runs_per_batch=per_batch,
                  resume=r.info, checkpoints=checkpoints, print_fn=print_fn)
        return
    parsed, config, hyper, axes = parse(cell_argv(env, algo, args))
    run_sweep(config, hyper, axes or [], parsed.seeds, cell_dir, overwrite=True, print_fn=print_fn,
              runs_per_batch=parsed.runs_per_batch)


def variant(algo: str, swept: Dict[str, float]) -> str:
    """A table row's name: the algo and its swept values (gnc beta=0 is SAC in our loop)."""
    return " ".join([algo] + [f"{k}={exact_text(v)}" for k, v in sorted(swept.items())])


def collect(out: Path, envs, algos):
    """Per env, per row: final returns over all seeds (a diverged seed scores its last finite
    evaluation), how many diverged, the curves and whether it is the claim's GNC row."""
    cells = {}
    for env in envs:
        rows = {}
        for algo in algos:
            root = out / "cells" / env / algo
            if not (root / "runs").is_dir():  # a cell copied without its runs (a GPU call's)
                raise ConfigError(f"cell {root} is finished but holds no runs/ folder, so its "
                                  f"table can't be made; delete the cell to run it again")
            rows.update(collect_runs(root, algo))
        cells[env] = rows
    return cells


def collect_runs(root: Path, algo: str) -> dict:
    """The rows of one sweep of ``algo`` (a comparison's cell, or any ``--sweep`` folder), as
    ``collect`` scores them, by its members in ``root/runs``."""
    rows = {}
    for d in sorted(p for p in (root / "runs").iterdir() if p.is_dir()):
        info = runlog.read_run_config(d)
        swept = info.get("sweep_run", {}).get("swept", {})
        own = info.get("hyper") == default_hyper(algo) if info else not swept
        row = rows.setdefault(variant(algo, swept), {
            "algo": algo, "claimed": algo == CLAIMED and own, "metrics": [], "diverged": 0})
        row["metrics"].append(runlog.read_metrics(d))
        row["diverged"] += run_status(d).get("status") == "diverged"
    for row in rows.values():
        longest = max(row["metrics"], key=len)
        row["final"] = [stats.run_score(m) for m in row["metrics"]]
        row["x"] = [line["env_steps"] for line in longest]
        row["curves"] = [stats.padded_curve(m, len(longest)) for m in row.pop("metrics")]
    return rows


def claim_pairs(rows: dict):
    """(GNC's row name, {baseline row: verdict.compare_pair}) on one env, or (None, {})."""
    gnc = [name for name, r in rows.items() if r["claimed"]]
    if len(gnc) != 1 or len(rows) < 2:
        return None, {}
    return gnc[0], {name: verdict.compare_pair(rows[gnc[0]]["final"], r["final"])
                    for name, r in rows.items() if name != gnc[0]}


def claim(rows: dict, judged=None) -> str:
    """Fig. 2's claim on one env (higher return, tighter spread than every baseline), judged
    by ``verdict``'s tests at the seeds there are (``judged``: ``claim_pairs(rows)`` if made
    already), with the baselines that decide it."""
    gnc, pairs = judged or claim_pairs(rows)
    if gnc is None:
        return "claim not checked (needs gnc at its own values and a baseline)"
    seeds = len(rows[gnc]["final"])
    said = verdict.judge(pairs)
    if said == verdict.HELD:
        return (f"claim **held** at {seeds} seeds: {gnc}'s return higher and its spread "
                f"tighter than every baseline's (Welch's t, Brown-Forsythe, p < {verdict.ALPHA})")
    if said == verdict.NOT_HELD:
        lower = [n for n, p in pairs.items() if p["return"] == "lower"]
        wider = [n for n, p in pairs.items() if p["spread"] == "wider"]
        why = ([f"return lower than {', '.join(lower)}"] if lower else []) + (
            [f"spread wider than {', '.join(wider)}"] if wider else [])
        return f"claim **not held** at {seeds} seeds: {gnc}'s " + "; ".join(why)
    return (f"claim **not distinguishable at {seeds} seeds**: no baseline is significantly "
            f"better or tighter than {gnc}, and not every one is significantly worse and wider")


def pair_lines(judged) -> List[str]:
    """The tests behind the claim (``claim_pairs``'s result): one line per baseline."""
    gnc, pairs = judged
    if gnc is None:
        return []
    lines = [f"| {gnc} against | mean difference | Welch p | return | Brown-Forsythe p | "
             f"spread |", "|---|---|---|---|---|---|"]
    for name, p in pairs.items():
        lines.append(f"| {name} | {p['diff']:+.1f} | {p['p_return']:.3f} | {p['return']} | "
                     f"{p['p_spread']:.3f} | {p['spread']} |")
    return lines + [""]


def write_tables(out: Path, cells) -> str:
    csv_rows, parts = [], []
    for env, rows in cells.items():
        summary = {name: stats.mean_ci(r["final"]) for name, r in rows.items()}
        best = max(summary, key=lambda n: np.nan_to_num(summary[n]["mean"], nan=-np.inf))
        lines = [f"### {env}", "", "| row | seeds | diverged | mean | 95% CI of the mean | std "
                 "| min | max | best (mean of each seed's best) |",
                 "|---|---|---|---|---|---|---|---|---|"]
        for name, r in rows.items():
            s, final = summary[name], np.asarray(r["final"], np.float64)
            best_of_seeds = float(np.mean([np.nanmax(c) for c in r["curves"]]))
            label = f"**{name}**" if name == best else name
            lines.append(f"| {label} | {s['n']} | {r['diverged']} | {s['mean']:.1f} | "
                         f"[{s['mean'] - s['ci95']:.1f}, {s['mean'] + s['ci95']:.1f}] | "
                         f"{s['std']:.1f} | {np.min(final):.1f} | {np.max(final):.1f} | "
                         f"{best_of_seeds:.1f} |")
            csv_rows.append({"env": env, "row": name, "algo": r["algo"], "seeds": s["n"],
                             "diverged": r["diverged"], "mean": s["mean"], "ci95": s["ci95"],
                             "std": s["std"], "min": float(np.min(final)),
                             "max": float(np.max(final)), "best": best_of_seeds})
        judged = claim_pairs(rows)
        parts.append("\n".join(lines + [""] + pair_lines(judged) + [claim(rows, judged), ""]))
    runlog.atomic_write(out / "table.csv", runlog.csv_bytes(csv_rows))
    table = "\n".join(parts)
    runlog.atomic_write(out / "table.md", (
        "Final eval return over seeds (the highest mean in bold); a diverged seed is scored as "
        "its last finite evaluation and counted. CI: the 95% confidence interval of the mean "
        "(Student's t); std: the spread between seeds; best: each seed's highest evaluation, "
        "averaged. The claim (Fig. 2: GNC's return higher and its spread tighter than every "
        "baseline's) is judged with Welch's t-test and the Brown-Forsythe test at p < 0.05 "
        "(gnc_brax/verdict.py). gnc beta=0 is SAC in our loop, bit for bit.\n\n"
        + table).encode())
    return table


def env_folder(out: Path, env: str) -> Path:
    """``out/cells/ENV`` made as folders of ours, one per part of a name like dmc/CheetahRun."""
    folder = manifest.subfolder(out, "cells")
    for part in env.split("/"):
        folder = manifest.subfolder(folder, part)
    return folder


def curves_path(out: Path, env: str) -> Path:
    """``curves_ENV.png``, a / in the env's name as _ (dmc/CheetahRun: curves_dmc_CheetahRun)."""
    return out / f"curves_{env.replace('/', '_')}.png"


def check_ours(out: Path) -> None:
    """A comparison writes only into an empty folder or one whose manifest names everything
    in it (an earlier run of the same comparison): a rerun replaces only what it wrote."""
    names = [p.name for p in out.iterdir() if not p.name.startswith(manifest.NAME)]
    foreign = manifest.foreign(out) if names and manifest.kept(out) else names
    if foreign:
        raise manifest.refusal(out, "--out", foreign)


def read_compare(out: Path) -> dict:
    return schemas.read_file(out / "compare.json", schemas.CompareFile)


def check_settings(out: Path, args) -> None:
    """A folder's cells were run with one set of settings; others would mix two experiments."""
    path = out / "compare.json"
    if path.exists():
        before = read_compare(out)
        now = {k: getattr(args, k) for k in SETTINGS}
        changed = [k for k in SETTINGS if before.get(k) != now[k]]
        if changed:
            raise ConfigError(f"--out {out} holds a comparison made with other settings "
                              f"({', '.join(f'--{k} {before.get(k)!r}' for k in changed)}); "
                              f"give those, or another --out")


def main(argv=None, print_fn=print) -> int:
    try:
        args = parse_args(sys.argv[1:] if argv is None else argv)
        envs = [e for e in args.envs.split(",") if e]
        algos = [a for a in args.algos.split(",") if a]
        for flag, names in (("envs", envs), ("algos", algos)):
            if not names:  # found by the entry-point fuzz: --envs '' made an empty table
                raise ConfigError(f"--{flag} {getattr(args, flag)!r} names none")
        for env in envs:
            try:
                get_spec(named(env))
            except UnknownEnvError as e:
                raise ConfigError(str(e)) from None
        for algo in algos:
            if algo not in ALGOS:
                raise ConfigError(f"unknown algo {algo!r}; available: {', '.join(ALGOS)}")
        if args.seeds <= 0:
            raise ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
        if args.sweep and not any(swept_by(a, args.sweep) for a in algos):
            raise ConfigError(f"--sweep {' '.join(args.sweep)}: no algo of {','.join(algos)} "
                              f"reads it, so it would change nothing")
        for env in envs:  # every cell's flags are checked before anything runs
            for algo in algos:
                parse(cell_argv(env, algo, args))
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} is a file, not a folder")
        if out.is_dir():
            check_ours(out)
        check_settings(out, args)
        try:
            out.mkdir(parents=True, exist_ok=True)
            if not os.access(out, os.W_OK | os.X_OK):
                raise PermissionError(13, "Permission denied")
        except OSError as e:
            raise ConfigError(f"--out {out}: can't write there "
                              f"({e.strerror or type(e).__name__})") from None
        manifest.start(out)
        known = read_compare(out) if (out / "compare.json").exists() else {}
        runlog.write_json(out / "compare.json", {
            "argv": argv if argv is not None else sys.argv,
            "envs": sorted(set(known.get("envs", [])) | set(envs)),
            "algos": sorted(set(known.get("algos", [])) | set(algos)),
            **{k: getattr(args, k) for k in SETTINGS}})
        for env in envs:
            for algo in algos:
                cell_dir = out / "cells" / env / algo
                if runlog.is_finished(cell_dir):
                    print_fn(f"{env}/{algo}: finished earlier, kept")
                    continue
                print_fn(f"{env}/{algo}: {args.seeds} seeds")
                env_folder(out, env)
                run_cell(env, algo, args, cell_dir, print_fn)
        cells = collect(out, envs, algos)
        print_fn(write_tables(out, cells))
        for env, rows in cells.items():
            stats.plot_curves(curves_path(out, env),
                              {name: {"x": r["x"], "runs": r["curves"]}
                               for name, r in rows.items()}, f"{env}: eval return")
        print_fn(f"results in {out}")
        lost = {(e, name): r["diverged"] for e, rows in cells.items()
                for name, r in rows.items() if r["diverged"]}
        if lost:  # as train.py's sweeps: 3 when a run diverged
            print("compare: diverged runs in " + ", ".join(
                f"{e}/{name} ({n})" for (e, name), n in lost.items()), file=sys.stderr)
            return 3
        return 0
    except ConfigError as e:
        print(f"compare: error: {one_line(e)}", file=sys.stderr)
        return 2
    except Interrupted as e:  # a signal stopped a cell at an epoch's end, with a checkpoint
        print(f"compare: stopped by signal {e.code - 128}; finished cells are kept and the cut "
              f"cell continues from its checkpoint: run the same command again", file=sys.stderr)
        return e.code


if __name__ == "__main__":
    from gnc_brax.run import interrupts
    interrupts.install("compare")
    interrupts.keeping("finished cells are kept; the same command runs the others again")
    sys.exit(interrupts.finish(main()))
