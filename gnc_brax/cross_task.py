"""One verdict across tasks, as RL papers now give it (Agarwal et al. 2021, the rliable package):
``python -m gnc_brax.cross_task COMPARE_DIR... --references FILE --out DIR``.

A COMPARE_DIR is ``gnc_brax.compare``'s ``--out`` (one or more tasks) or a sweep's folder
(``train.py --sweep beta=0,0.05 --out DIR``: one task, a row per swept value). Every seed's final
return (a diverged seed scored as the comparison scores it, never dropped) is normalized per
task as ``(R - random) / (best - random)``: ``random`` a uniform random policy's return
(``bench/random_scores.py``, the FILE), ``best`` the task's known optimum where the FILE gives
one, else the highest seed's final return among every row of the task here (said per task).
Then, over the tasks together, with rliable's stratified bootstrap (seeds resampled within each
task; ``REPS`` draws):

* the interquartile mean (IQM) of each row's normalized scores with its 95% CI;
* the probability of improvement P(GNC > X) of the claimed GNC row over each other row;
* the performance profiles (the fraction of runs above each normalized score τ);
* the bound: the ratio of GNC's to SAC's (``gnc beta=0``) mean normalized score, its CI, and
  its one-sided 95% upper bound ("GNC's mean is at most X% above SAC's").

Rows must have the same seeds on every task they share; a task missing a row leaves that row
out of the view (said). Writes cross_task.md, cross_task.json and cross_task.png in DIR.
"""
import argparse
import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from gnc_brax.errors import one_line

REPS = 20000
OUTPUTS = ("cross_task.md", "cross_task.json", "cross_task.png")
SEED = 0  # the bootstrap's: the same files give the same CIs
CLAIMED, SAC = "gnc beta=0.05", "gnc beta=0"


class CrossTaskError(Exception):
    pass


def read_tasks(folders: List[Path]) -> Dict[str, Dict[str, List[float]]]:
    """tasks[env][row] = every seed's final return, from each comparison's cells, or from a
    sweep's folder (``train.py --sweep``: its members' rows, scored as a comparison's)."""
    from gnc_brax.compare import collect, collect_runs, read_compare  # lazy: jax
    from gnc_brax.records import runlog  # lazy: jax
    tasks: Dict[str, Dict[str, List[float]]] = {}
    for folder in folders:
        if (folder / "compare.json").is_file():
            known = read_compare(folder)
            algos = [a for a in known.get("algos", [])
                     if all((folder / "cells" / e / a / "runs").is_dir() for e in known["envs"])]
            found = collect(folder, known["envs"], algos)
        elif (folder / runlog.CONFIG).is_file() and (folder / "runs").is_dir():
            config = runlog.read_config(folder)["config"]
            found = {config["env"]: collect_runs(folder, config["algo"])}
        else:
            raise CrossTaskError(f"{folder} is neither a comparison's folder (no compare.json) "
                                 f"nor a sweep's (config.json and runs/)")
        for env, rows in found.items():
            tasks.setdefault(env, {}).update({name: r["final"] for name, r in rows.items()})
    return tasks


def normalize(tasks, references: dict) -> Dict[str, dict]:
    """Per task: the references used and each row's normalized scores."""
    out = {}
    for env, rows in tasks.items():
        ref = references.get(env)
        if ref is None:
            raise CrossTaskError(f"--references has no random return for {env}: run "
                                 f"python bench/random_scores.py {env} --json FILE")
        seen = max(max(v) for v in rows.values())
        best, source = (ref["best"], ref.get("best_source") or "known") if ref.get(
            "best") is not None else (seen, "the best seed here")
        if not best > ref["random"]:
            raise CrossTaskError(f"{env}: best {best} is not above random {ref['random']}")
        scale = best - ref["random"]
        out[env] = {"random": ref["random"], "best": best, "best_source": source,
                    "rows": {n: [(x - ref["random"]) / scale for x in v]
                             for n, v in rows.items()}}
    return out


def score_matrix(normalized, row: str, envs: List[str]) -> np.ndarray:
    """[seeds, tasks] of one row (rliable's layout)."""
    return np.array([normalized[e]["rows"][row] for e in envs], np.float64).T


def view(normalized, reps: int = REPS) -> dict:
    import warnings
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    from rliable import library as rly, metrics
    envs = sorted(normalized)
    common = sorted(set.intersection(*(set(normalized[e]["rows"]) for e in envs)))
    left_out = sorted(set.union(*(set(normalized[e]["rows"]) for e in envs)) - set(common))
    seeds = {r: {len(normalized[e]["rows"][r]) for e in envs} for r in common}
    uneven = [r for r, s in seeds.items() if len(s) > 1]
    if uneven:
        raise CrossTaskError(f"rows with different seed counts across tasks: {uneven}")
    scores = {r: score_matrix(normalized, r, envs) for r in common}
    rng = lambda: np.random.RandomState(SEED)
    iqm, iqm_ci = rly.get_interval_estimates(
        scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps, random_state=rng())
    mean, mean_ci = rly.get_interval_estimates(
        scores, lambda x: np.array([metrics.aggregate_mean(x)]), reps=reps, random_state=rng())
    out = {"envs": envs, "rows": common, "left_out": left_out, "reps": reps,
           "iqm": {r: [float(iqm[r][0]), *map(float, iqm_ci[r][:, 0])] for r in common},
           "mean": {r: [float(mean[r][0]), *map(float, mean_ci[r][:, 0])] for r in common}}
    if CLAIMED in common:
        pairs = {f"{CLAIMED} > {r}": (scores[CLAIMED], scores[r]) for r in common
                 if r != CLAIMED}
        if pairs:
            poi, poi_ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement,
                                                     reps=max(reps // 4, 100), random_state=rng())
            out["probability_of_improvement"] = {
                k: [float(poi[k]), *map(float, poi_ci[k][:, 0])] for k in pairs}
    if CLAIMED in common and SAC in common:
        ratio = lambda g, s: np.array([np.mean(g) / np.mean(s)])
        pair = {"ratio": (scores[CLAIMED], scores[SAC])}
        point, ci = rly.get_interval_estimates(pair, ratio, reps=reps, random_state=rng())
        _, upper = rly.get_interval_estimates(pair, ratio, reps=REPS, random_state=rng(),
                                              confidence_interval_size=0.90)
        out["ratio_to_sac"] = {"ratio": float(point["ratio"][0]),
                               "ci95": [float(ci["ratio"][0, 0]), float(ci["ratio"][1, 0])],
                               "upper95_one_sided": float(upper["ratio"][1, 0])}
    taus = np.linspace(-0.25, 1.25, 61)
    profiles, profile_cis = rly.create_performance_profile(scores, taus, reps=max(reps // 10, 100))
    out["profiles"] = {"tau": taus.tolist(),
                       **{r: {"fraction": profiles[r].tolist(),
                              "ci": profile_cis[r].tolist()} for r in common}}
    return out


def text(normalized, result) -> str:
    lines = ["| task | random | best (source) |", "|---|---|---|"]
    for env in result["envs"]:
        n = normalized[env]
        lines.append(f"| {env} | {n['random']:.2f} | {n['best']:.2f} ({n['best_source']}) |")
    lines += ["", "| row | IQM of normalized scores [95% CI] | mean [95% CI] |", "|---|---|---|"]
    for r in result["rows"]:
        i, m = result["iqm"][r], result["mean"][r]
        lines.append(f"| {r} | {i[0]:.3f} [{i[1]:.3f}, {i[2]:.3f}] | "
                     f"{m[0]:.3f} [{m[1]:.3f}, {m[2]:.3f}] |")
    if "probability_of_improvement" in result:
        lines += ["", "| probability of improvement | P [95% CI] |", "|---|---|"]
        for k, (p, lo, hi) in result["probability_of_improvement"].items():
            lines.append(f"| P({k}) | {p:.2f} [{lo:.2f}, {hi:.2f}] |")
    if "ratio_to_sac" in result:
        r = result["ratio_to_sac"]
        upper = r["upper95_one_sided"]
        bound = (f"at most {100 * (upper - 1):.0f}% above SAC's" if upper >= 1 else
                 f"below SAC's by at least {100 * (1 - upper):.0f}%")
        lines += ["", f"GNC's mean normalized score / SAC's: {r['ratio']:.3f} (95% CI "
                      f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]): at 95% confidence GNC's mean "
                      f"is {bound} (one-sided upper bound {upper:.3f})."]
    if result["left_out"]:
        lines += ["", f"Left out (not run on every task): {', '.join(result['left_out'])}."]
    lines += ["", f"{len(result['envs'])} tasks, rliable's stratified bootstrap "
                  f"({result['reps']} draws, seed {SEED})."]
    return "\n".join(lines) + "\n"


def figure(path: Path, result) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    rows = result["rows"]
    for i, r in enumerate(rows):
        point, lo, hi = result["iqm"][r]
        left.errorbar([point], [i], xerr=[[point - lo], [hi - point]], fmt="o", capsize=4)
    left.set_yticks(range(len(rows)), rows)
    left.set_xlabel("IQM of normalized final return (95% stratified-bootstrap CI)")
    left.grid(alpha=0.3)
    taus = np.array(result["profiles"]["tau"])
    for r in rows:
        prof = result["profiles"][r]
        line, = right.plot(taus, prof["fraction"], label=r)
        ci = np.array(prof["ci"])
        right.fill_between(taus, ci[0], ci[1], alpha=0.15, color=line.get_color())
    right.set_xlabel("normalized score τ")
    right.set_ylabel("fraction of runs with score > τ")
    right.legend(fontsize=8)
    right.grid(alpha=0.3)
    fig.suptitle(f"{len(result['envs'])} tasks: {', '.join(result['envs'])}")
    fig.tight_layout()
    fig.savefig(path)  # claimed by report()
    plt.close(fig)


def report(folders: List[Path], references: Path, out: Path, reps: int = REPS) -> str:
    """cross_task.{md,json,png} in ``out`` (made if missing) -> the tables. ``references``:
    bench/random_scores.py's file."""
    from gnc_brax.records import schemas  # lazy: pydantic
    refs = schemas.read_file(references, schemas.ReferencesFile)
    normalized = normalize(read_tasks(folders), refs)
    from gnc_brax.records import manifest, runlog  # lazy: jax
    manifest.claim_outputs(out, list(OUTPUTS))
    print(f"cross_task: {len(normalized)} tasks, rliable's stratified bootstrap, {reps} draws "
          f"(a minute or two on a CPU at the default)", file=sys.stderr, flush=True)
    result = view(normalized, reps)
    body = text(normalized, result)
    for name, data in (("cross_task.md", body.encode()),
                       ("cross_task.json", (json.dumps({"normalized": normalized, **result},
                                                       indent=1) + "\n").encode())):
        runlog.atomic_write(out / name, data)
    figure(out / "cross_task.png", result)
    return body


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gnc_brax.cross_task",
                                     description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("folders", nargs="+", metavar="COMPARE_DIR")
    parser.add_argument("--references", required=True,
                        help="JSON of each task's random return (and optionally best): "
                             "bench/random_scores.py's file")
    parser.add_argument("--out", required=True,
                        help="folder for cross_task.{md,json,png}, made if missing")
    parser.add_argument("--reps", type=int, default=REPS,
                        help=f"bootstrap draws [default: {REPS}]")
    args = parser.parse_args(argv)
    try:
        if args.reps < 100:
            raise CrossTaskError(f"--reps must be at least 100, got {args.reps}")
        print(report([Path(f) for f in args.folders], Path(args.references), Path(args.out),
                     args.reps))
    except (CrossTaskError, OSError, ValueError) as e:
        print(f"{parser.prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
