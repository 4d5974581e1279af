"""What GNC changed inside training, read from run folders:
``python -m gnc_brax.mechanism_report FOLDER... [--out DIR]``.

A FOLDER is a run, a sweep, a comparison's cell or a whole comparison (``gnc_brax.compare``'s
``--out``). Runs are grouped into rows by env, algorithm and swept values (``gnc beta=0`` is SAC
in our loop). Per env this writes ``mechanism_ENV.png`` (each metric of ``gnc_brax.mechanism``
over env steps, mean and 95% CI over seeds) and one ``mechanism.md`` with:

* each row's metrics, a seed's score being the mean over its run's evaluations (training as a
  whole, not its last noisy epoch; the return: its final evaluation, as ``compare`` scores it),
  mean [95% CI] over seeds, diverged seeds counted;
* each GNC row against the ``beta=0`` row of its env, per metric: Welch's t-test at p < 0.05
  (``verdict.compare_pair``), read as lower / higher / n.d.;
* the GNC terms' size at the run's β against the Q term of the same loss and against the
  reward: what β means on this task.
"""
import argparse
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from gnc_brax.errors import one_line
from gnc_brax.records import runlog, manifest
from gnc_brax.stats import mean_ci, MIN_SEEDS_FOR_BAND, curve_band, spread_words, run_score
from gnc_brax.verdict import compare_pair

METRICS = {  # name -> what the figure and the table call it
    "eval_return": "final eval return",
    "overestimation": "overestimation Q - G",
    "value_return": "G, the return it is read against",
    "grad_a_q_policy": "‖∇ₐQ‖ at π's actions",
    "grad_a_q_policy_p95": "‖∇ₐQ‖, 95th percentile",
    "grad_a_q_sum": "Σᵢ ∂Q/∂aᵢ (constraint 9)",
    "critic_grad_norm": "critic loss gradient norm",
    "actor_grad_norm": "actor loss gradient norm",
    "action_change": "‖aₜ₊₁ - aₜ‖ (eval)",
    "policy_lipschitz": "‖∂π/∂s‖₂ (eval)",
}
TESTED = ("eval_return", "overestimation", "grad_a_q_policy", "grad_a_q_sum", "action_change",
          "policy_lipschitz")  # each GNC row against beta=0
TERMS = (("critic_gnc_term", "critic_q_term", "value penalty β‖∇ₐ'Q'‖ in the target"),
         ("actor_gnc_term", "actor_q_term", "regularizer β/√\\|A\\| \\|Σᵢ∂Q/∂aᵢ\\| in the actor"))


class ReportError(Exception):
    pass


def run_folders(path: Path) -> List[Path]:
    """Every run folder at or under ``path`` (a run, sweep, cell or comparison)."""
    if not path.is_dir():
        raise ReportError(f"no such folder: {path}")
    if (path / runlog.METRICS).exists():
        return [path]
    found = sorted(p.parent for p in path.rglob(runlog.METRICS))
    if not found:
        raise ReportError(f"{path} holds no {runlog.METRICS}: not a run, sweep or comparison")
    return found


def row_of(run_dir: Path):
    """(env, row label) from the run's config.json."""
    info = runlog.read_run_config(run_dir)
    config = info.get("config", {})
    swept = info.get("sweep_run", {}).get("swept", {})
    from gnc_brax.compare import variant  # lazy: flax
    return config.get("env", "?"), variant(config.get("algo", "?"), swept), info.get("hyper", {})


def read_rows(folders: List[Path]) -> Dict[str, Dict[str, dict]]:
    """rows[env][label] = {"runs": [records of each run], "hyper": [...]}"""
    rows: Dict[str, Dict[str, dict]] = {}
    for folder in folders:
        env, label, hyper = row_of(folder)
        row = rows.setdefault(env, {}).setdefault(label, {"runs": [], "hyper": []})
        row["runs"].append(runlog.read_metrics(folder))
        row["hyper"].append(hyper)
    return rows


def column(records: List[dict], name: str) -> np.ndarray:
    return np.array([np.nan if not isinstance(r.get(name), (int, float)) else float(r[name])
                     for r in records])


def run_mean(records: List[dict], name: str) -> float:
    """A run's score on a metric: the mean over its evaluations (NaN: never measured); on the
    return, its final evaluation as the comparisons score it (a diverged run's last finite)."""
    if name == "eval_return":
        return run_score(records)
    values = column(records, name)
    values = values[np.isfinite(values)]
    return float(np.mean(values)) if values.size else math.nan


def seeds_of(row: dict, name: str) -> np.ndarray:
    return np.array([run_mean(r, name) for r in row["runs"]])


def cell(values: np.ndarray) -> str:
    """mean [95% CI] over the seeds with a finite score; the others counted, never hidden (a
    final evaluation that came out non-finite, say)."""
    finite = values[np.isfinite(values)]
    lost = f" ({values.size - finite.size} of {values.size} not finite)" if (
        finite.size < values.size) else ""
    if not finite.size:
        return "–" + lost
    s = mean_ci(finite)
    if finite.size < 2:
        return f"{s['mean']:.3g}" + lost
    return f"{s['mean']:.3g} [{s['mean'] - s['ci95']:.3g}, {s['mean'] + s['ci95']:.3g}]" + lost


def baseline_label(labels) -> Optional[str]:
    return next((l for l in labels if l.startswith("gnc ") and "beta=0" in l.split()), None)


def table(env: str, rows: Dict[str, dict]) -> str:
    names = [n for n in METRICS if any(np.isfinite(seeds_of(r, n)).any() for r in rows.values())]
    lines = [f"### {env}", "",
             "| row | seeds | " + " | ".join(METRICS[n] for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for label, row in rows.items():
        lines.append(f"| {label} | {len(row['runs'])} | "
                     + " | ".join(cell(seeds_of(row, n)) for n in names) + " |")
    base = baseline_label(rows)
    tested = [n for n in TESTED if n in names]
    others = [l for l in rows if l.startswith("gnc") and l != base and base]
    if others:
        lines += ["", f"| against {base} (Welch p) | "
                  + " | ".join(METRICS[n] for n in tested) + " |",
                  "|---|" + "---|" * len(tested)]
        for label in others:
            parts = []
            for n in tested:
                g, b = seeds_of(rows[label], n), seeds_of(rows[base], n)
                pair = compare_pair(g[np.isfinite(g)], b[np.isfinite(b)])
                lost = (~np.isfinite(g)).sum() + (~np.isfinite(b)).sum()
                parts.append(f"{pair['return']} ({pair['diff']:+.3g}, p {pair['p_return']:.2f})"
                             + (f", {lost} non-finite seed(s) left out" if lost else ""))
            lines.append(f"| {label} | " + " | ".join(parts) + " |")
    term_rows = []
    for label, row in rows.items():
        for term, q, words in TERMS:
            t, qv, r = seeds_of(row, term), seeds_of(row, q), seeds_of(row, "reward_abs")
            if np.isfinite(t).any() and np.nanmax(np.abs(t)) > 0:  # β = 0: no term
                term_rows.append(f"| {label} | {words} | {cell(t)} | {cell(t / qv)} | "
                                 f"{cell(t / r)} |")
    if term_rows:
        lines += ["", "| row | GNC term | its size | against the Q term | against c·\\|r\\| |",
                  "|---|---|---|---|---|"] + term_rows
    return "\n".join(lines) + "\n"


def figure(path: Path, env: str, rows: Dict[str, dict]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [n for n in METRICS if any(np.isfinite(seeds_of(r, n)).any() for r in rows.values())]
    cols = 4
    fig, axes = plt.subplots(math.ceil(len(names) / cols), cols, dpi=100, squeeze=False,
                             figsize=(4 * cols, 3.2 * math.ceil(len(names) / cols)))
    for ax, name in zip(axes.flat, names):
        for label, row in rows.items():
            length = max(len(r) for r in row["runs"])
            runs = [np.pad(column(r, name), (0, length - len(r)), constant_values=np.nan)
                    for r in row["runs"]]
            x = next(column(r, "env_steps") for r in row["runs"] if len(r) == length)
            mean, ci = curve_band(runs)
            line, = ax.plot(x, mean, label=label)
            if len(runs) >= MIN_SEEDS_FOR_BAND:
                ax.fill_between(x, mean - ci, mean + ci, alpha=0.2, color=line.get_color())
        ax.set_title("eval return" if name == "eval_return" else METRICS[name], fontsize=9)
        ax.set_xlabel("env steps", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    counts = [len(r["runs"]) for r in rows.values()]
    fig.suptitle(f"{env}: what each algorithm's training did ({spread_words(counts)} over "
                 f"seeds)")
    fig.tight_layout()
    fig.savefig(path)  # claimed by report()
    plt.close(fig)


def figure_name(env: str) -> str:
    return f"mechanism_{env.replace('/', '_')}.png"


def report(runs: List[Path], out: Path) -> str:
    """mechanism.md and one figure per env in ``out`` (made if missing; a file of those names
    that is a user's is refused, never replaced) -> the tables."""
    rows = read_rows(runs)
    manifest.claim_outputs(out, ["mechanism.md"] + [figure_name(env) for env in rows])
    text = "\n".join(table(env, env_rows) for env, env_rows in rows.items())
    for env, env_rows in rows.items():
        figure(out / figure_name(env), env, env_rows)
    runlog.atomic_write(out / "mechanism.md", text.encode())
    return text + f"\nwrote {out / 'mechanism.md'} and {len(rows)} figure(s)"


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gnc_brax.mechanism_report",
                                     description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("folders", nargs="+", metavar="FOLDER",
                        help="runs, sweeps, comparison cells or comparisons")
    parser.add_argument("--out", default=".", help="folder for mechanism.md and the figures, "
                                                   "made if missing [default: .]")
    args = parser.parse_args(argv)
    try:
        runs = [run for f in args.folders for run in run_folders(Path(f))]
        print(report(runs, Path(args.out)))
    except (ReportError, OSError, ValueError) as e:  # ConfigError: a damaged record, a user's file
        print(f"{parser.prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
