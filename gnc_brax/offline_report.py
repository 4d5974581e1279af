"""The offline table (App. G, Fig. 4): ``python -m gnc_brax.offline_report CELLS --out DIR``.

CELLS holds one offline run folder of 5 seeds per setting, dataset and algorithm,
``CELLS/SETTING/DATASET/ALGO`` (``train.py --offline DATASET --algo ALGO --seeds 5 --out ...``;
``bench/offline_suite.sh`` makes them). A setting is a set of hyperparameters: App. G's (one
set shared by every algorithm) or each method's own. GNC-BC's own settings are App. G's, so its
cell is run once; a setting folder without it reads it from the other (said in the table).

Every seed is scored by its final ``normalized_score``, D4RL's ``100 (R - random) / (expert -
random)`` with the references the dataset records; a diverged seed, or one whose final
evaluation is NaN (the physics blew up in an episode), is scored as its last finite evaluation
and counted in its cell, never dropped. Per setting it writes:

* per dataset and algorithm: the mean and 95% CI over seeds (Student's t), the diverged seeds;
* GNC-BC against each baseline per dataset, the online suite's test (``gnc_brax.verdict``):
  Welch's t for the score, Brown-Forsythe for the spread; **held** (higher and tighter), **not
  held** (lower or wider), **n.d.** (not distinguishable at these seeds);
* across datasets, rliable's interquartile mean with its stratified-bootstrap 95% CI and the
  probability of improvement P(GNC-BC > X), and the ranking by IQM next to Fig. 4's;
* the learning curves (normalized score against updates, mean and 95% CI), and how much each
  algorithm still moved over the second half of training (the curves' flattening, in numbers).

Writes offline.md, offline.json and offline_SETTING_TASK.png in DIR.
"""
import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from gnc_brax.errors import ConfigError, one_line
from gnc_brax.stats import padded_curve, run_score, mean_ci, curve_band
from gnc_brax import verdict
from gnc_brax.records import manifest

CLAIMED = "gnc-bc"
BASELINES = ("td3-bc", "iql", "bcq")
SAME_IN_BOTH = ("gnc-bc",)  # its own settings are App. G's: one cell serves both tables
REPS = 20000
SEED = 0  # the bootstrap's: the same cells give the same CIs
KEY = "normalized_score"
# How App. G describes Fig. 4 (the paper gives no table): the ranking to set ours beside.
PAPER_RANKING = ("GNC-BC close to TD3+BC on expert datasets; elsewhere GNC-BC's converged score "
                 "higher and its spread tighter than every baseline's, except on Hopper")


class ReportError(ConfigError):
    pass


def read_cell(folder: Path) -> dict:
    """One cell: each seed's final normalized score, curve, and whether it diverged."""
    from gnc_brax.records import runlog  # lazy: jax
    runs = sorted((folder / "runs").glob("*/metrics.jsonl")) if (folder / "runs").is_dir() \
        else ([folder / "metrics.jsonl"] if (folder / "metrics.jsonl").is_file() else [])
    if not runs:
        raise ReportError(f"{folder}: no runs (runs/*/metrics.jsonl)")
    metrics = [runlog.read_metrics(r.parent) for r in runs]
    length = max(len(m) for m in metrics)
    if not length:
        raise ReportError(f"{folder}: its runs hold no evaluation yet")
    x = next(m for m in metrics if len(m) == length)
    status = [runlog.read_status(r.parent) if (r.parent / runlog.STATUS).is_file() else {}
              for r in runs]  # none yet: a run still in its first epochs
    return {"final": [seed_score(m) for m in metrics],
            "nonfinite_final": sum(1 for m in metrics if not np.isfinite(run_score(m, KEY))),
            "curves": [padded_curve(m, length, KEY) for m in metrics],
            "updates": [int(r["updates"]) for r in x],
            "diverged": sum(1 for s in status if s.get("status") == "diverged"),
            # else still running, or stopped: said in its cell
            "complete": all(s.get("finished") or s.get("status") == "diverged" for s in status)}


def seed_score(metrics: List[dict]) -> float:
    """A seed's score: its last finite evaluation. An evaluation comes out non-finite when the
    env's physics blew up in one of its episodes (MJX's inverted_double_pendulum does, under
    some policies); such a seed is scored, as a diverged one, by its last finite evaluation and
    counted in its cell (``nonfinite_final``), never dropped."""
    values = [m[KEY] for m in metrics if m.get(KEY) is not None and np.isfinite(m[KEY])]
    return float(values[-1]) if values else float("nan")


def read_cells(root: Path, pending: Optional[List[str]] = None
               ) -> Dict[str, Dict[str, Dict[str, dict]]]:
    """cells[setting][dataset][algo]; an algorithm of SAME_IN_BOTH missing from a setting is
    read from the setting that has it."""
    if not root.is_dir():
        raise ReportError(f"{root}: no such folder")
    cells: Dict[str, Dict[str, Dict[str, dict]]] = {}
    for setting in sorted(p for p in root.iterdir() if p.is_dir()):
        for dataset in sorted(p for p in setting.iterdir() if p.is_dir()):
            for algo in sorted(p for p in dataset.iterdir() if (p / "config.json").is_file()):
                if not any(algo.glob("runs/*/metrics.jsonl")) and not (algo / "metrics.jsonl"
                                                                        ).is_file():
                    if pending is not None:
                        pending.append(f"{setting.name}/{dataset.name}/{algo.name}")
                    continue  # started, no evaluation yet: said in the table, not scored
                cells.setdefault(setting.name, {}).setdefault(dataset.name, {})[algo.name] = \
                    {**read_cell(algo), "from": setting.name}
    if not cells:
        raise ReportError(f"{root}: no cells (SETTING/DATASET/ALGO/config.json)")
    for algo in SAME_IN_BOTH:
        for setting, datasets_ in cells.items():
            for dataset, algos in datasets_.items():
                if algo not in algos:
                    donor = [s for s in cells if algo in cells[s].get(dataset, {})]
                    if donor:
                        algos[algo] = cells[donor[0]][dataset][algo]
    return cells


def table_rows(setting_cells: Dict[str, Dict[str, dict]]) -> List[dict]:
    rows = []
    for dataset, algos in sorted(setting_cells.items()):
        stats = {a: mean_ci(c["final"]) for a, c in algos.items()}
        pairs = ({b: verdict.compare_pair(algos[CLAIMED]["final"], algos[b]["final"])
                  for b in BASELINES if b in algos} if CLAIMED in algos else {})
        for p in pairs.values():
            p["verdict"] = ("not held" if p["return"] == "lower" or p["spread"] == "wider" else
                            "held" if p["return"] == "higher" and p["spread"] == "tighter" else
                            "n.d.")
        rows.append({"dataset": dataset, "stats": stats, "pairs": pairs,
                     "claim": verdict.judge(pairs) if pairs else None,
                     "diverged": {a: c["diverged"] for a, c in algos.items()},
                     "nonfinite_final": {a: c["nonfinite_final"] for a, c in algos.items()},
                     "complete": {a: c["complete"] for a, c in algos.items()},
                     "from": {a: c["from"] for a, c in algos.items()},
                     "second_half": {a: second_half_change(c) for a, c in algos.items()}})
    return rows


def second_half_change(cell: dict) -> float:
    """Mean over seeds of the final score minus the score at half the updates."""
    curves = np.asarray(cell["curves"], np.float64)
    mid = (curves.shape[1] - 1) // 2
    return float(np.nanmean(curves[:, -1] - curves[:, mid]))


def aggregate(setting_cells: Dict[str, Dict[str, dict]], reps: int) -> dict:
    """rliable over datasets: IQM and its CI per algorithm, P(GNC-BC > X)."""
    import warnings
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    from rliable import library as rly, metrics
    datasets_ = sorted(setting_cells)
    algos = sorted(set.intersection(*(set(a) for a in setting_cells.values())))
    seeds = {a: {len(setting_cells[d][a]["final"]) for d in datasets_} for a in algos}
    uneven = [a for a, s in seeds.items() if len(s) > 1]
    if uneven:
        raise ReportError(f"algorithms with different seed counts across datasets: {uneven}")
    # rliable's layout: [seeds, tasks]; scores in units of the expert's (1 = 100).
    scores = {a: np.array([setting_cells[d][a]["final"] for d in datasets_], np.float64).T / 100
              for a in algos}
    rng = lambda: np.random.RandomState(SEED)
    iqm, iqm_ci = rly.get_interval_estimates(
        scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps, random_state=rng())
    out = {"datasets": datasets_, "algos": algos, "reps": reps,
           "iqm": {a: [100 * float(iqm[a][0]), *(100 * float(v) for v in iqm_ci[a][:, 0])]
                   for a in algos}}
    if CLAIMED in algos:
        pairs = {f"{CLAIMED} > {a}": (scores[CLAIMED], scores[a]) for a in algos if a != CLAIMED}
        poi, poi_ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement,
                                                 reps=max(reps // 4, 100), random_state=rng())
        out["probability_of_improvement"] = {k: [float(poi[k]), *map(float, poi_ci[k][:, 0])]
                                             for k in pairs}
    out["ranking"] = sorted(algos, key=lambda a: -out["iqm"][a][0])
    return out


def _fmt(s: dict) -> str:
    return "NaN" if not np.isfinite(s["mean"]) else (
        f"{s['mean']:.1f} [{s['mean'] - s['ci95']:.1f}, {s['mean'] + s['ci95']:.1f}]")


ORDER = (CLAIMED,) + BASELINES


def ordered(algos) -> List[str]:
    return sorted(algos, key=lambda a: (ORDER.index(a) if a in ORDER else len(ORDER), a))


def setting_text(setting: str, rows: List[dict], agg: dict) -> str:
    algos = ordered({a for r in rows for a in r["stats"]})
    lines = [f"### {setting}", "",
             "| dataset | " + " | ".join(algos) + " | GNC-BC against each |",
             "|---|" + "---|" * (len(algos) + 1)]
    for r in rows:
        cells = []
        for a in algos:
            if a not in r["stats"]:
                cells.append("not run")
                continue
            text = _fmt(r["stats"][a])
            if r["diverged"].get(a):
                text += f" ({r['diverged'][a]} diverged)"
            if r["nonfinite_final"].get(a):
                n = r["nonfinite_final"][a]
                text += f" ({n} NaN final evaluation{'s' if n > 1 else ''})"
            if not r["complete"].get(a, True):
                text += " (unfinished)"
            cells.append(f"**{text}**" if a == max(r["stats"], key=lambda k: np.nan_to_num(
                r["stats"][k]["mean"], nan=-np.inf)) else text)
        verdicts = "; ".join(f"{b} {p['verdict']} (score {p['return']}, p {p['p_return']:.3f}; "
                             f"spread {p['spread']})" for b, p in r["pairs"].items())
        lines.append(f"| {r['dataset']} | " + " | ".join(cells) + f" | {verdicts} |")
    every = ordered(agg["algos"])  # those with a cell on every dataset
    lines += ["", "| across datasets | " + " | ".join(every) + " |",
              "|---|" + "---|" * len(every),
              "| IQM [95% CI] | " + " | ".join(
                  f"{v[0]:.1f} [{v[1]:.1f}, {v[2]:.1f}]" for v in (agg["iqm"][a] for a in every))
              + " |",
              "| second half's change (mean over datasets) | " + " | ".join(
                  f"{np.mean([r['second_half'][a] for r in rows]):+.1f}" for a in every) + " |"]
    partial = [a for a in algos if a not in every]
    if partial:
        lines += ["", f"Left out of the aggregate (not run on every dataset): "
                      f"{', '.join(partial)}."]
    if "probability_of_improvement" in agg:
        lines += ["", "P(GNC-BC > X) [95% CI]: " + "; ".join(
            f"{k.split(' > ')[1]} {v[0]:.2f} [{v[1]:.2f}, {v[2]:.2f}]"
            for k, v in agg["probability_of_improvement"].items())]
    counts = {}
    for r in rows:
        for b, p in r["pairs"].items():
            counts.setdefault(b, {"held": 0, "not held": 0, "n.d.": 0})[p["verdict"]] += 1
    lines += ["", "GNC-BC's claim per dataset (held / not held / n.d.): " + "; ".join(
        f"against {b} {c['held']} / {c['not held']} / {c['n.d.']}" for b, c in counts.items()),
              "", f"Ranking by IQM: {' > '.join(agg['ranking'])}. Fig. 4 (as App. G describes "
                  f"it): {PAPER_RANKING}."]
    shared = sorted({a for r in rows for a, f in r["from"].items() if f != setting})
    if shared:
        lines += ["", f"{', '.join(shared)}: the cells of setting "
                      f"{rows[0]['from'][shared[0]]} (their own settings are App. G's)."]
    return "\n".join(lines)


def task_of(dataset: str) -> str:
    from gnc_brax.records.datasets import KINDS  # lazy: jax
    for kind in sorted(KINDS, key=len, reverse=True):
        if dataset.endswith(f"-{kind}"):
            return dataset[:-len(kind) - 1]
    return dataset


def figures(setting: str, setting_cells, out: Path) -> List[str]:
    """One figure per task: a panel per dataset, normalized score against updates."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = []
    by_task: Dict[str, List[str]] = {}
    for dataset in sorted(setting_cells):
        by_task.setdefault(task_of(dataset), []).append(dataset)
    for task, datasets_ in by_task.items():
        fig, axes = plt.subplots(1, len(datasets_), figsize=(4 * len(datasets_), 3.4), dpi=100,
                                 squeeze=False)
        for ax, dataset in zip(axes[0], datasets_):
            for algo in ordered(setting_cells[dataset]):
                cell = setting_cells[dataset][algo]
                mean, ci = curve_band(cell["curves"])
                color = f"C{ordered(ORDER + (algo,)).index(algo)}"  # one colour per algorithm
                ax.plot(cell["updates"], mean, label=algo, color=color)
                ax.fill_between(cell["updates"], mean - ci, mean + ci, alpha=0.2, color=color)
            ax.set_title(dataset, fontsize=9)
            ax.set_xlabel("updates")
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("normalized score (mean, 95% CI)")
        axes[0][0].legend(fontsize=7)
        fig.suptitle(f"{task}, {setting} settings", fontsize=10)
        fig.tight_layout()
        name = f"offline_{setting}_{task.replace('/', '_')}.png"
        fig.savefig(out / name)
        plt.close(fig)
        names.append(name)
    return names


def report(root: Path, out: Path, reps: int = REPS) -> str:
    started: List[str] = []  # cells started, without an evaluation yet
    cells = read_cells(root, started)
    tasks = {task_of(d) for s in cells.values() for d in s}
    pngs = [f"offline_{s}_{t.replace('/', '_')}.png" for s in cells for t in sorted(tasks)]
    manifest.claim_outputs(out, ["offline.md", "offline.json"] + pngs)
    parts, result = [], {}
    for setting, setting_cells in cells.items():
        rows = table_rows(setting_cells)
        agg = aggregate(setting_cells, reps)
        parts.append(setting_text(setting, rows, agg))
        figures(setting, setting_cells, out)
        result[setting] = {"rows": rows, "aggregate": agg}
    pending = (f"Started, with no evaluation yet (left out): {', '.join(started)}.\n\n"
               if started else "")
    text = (pending + f"Final normalized score over seeds, mean [95% CI] (the highest mean in bold); "
            f"GNC-BC against each baseline by Welch's t (score) and Brown-Forsythe (spread) at "
            f"p < 0.05; IQM by rliable's stratified bootstrap ({reps} draws).\n\n"
            + "\n\n".join(parts) + "\n")
    (out / "offline.md").write_text(text)
    (out / "offline.json").write_text(json.dumps(result, indent=1, default=float))
    return text


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gnc_brax.offline_report",
                                     description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("cells", metavar="CELLS", help="folder of SETTING/DATASET/ALGO cells")
    parser.add_argument("--out", required=True, help="folder for offline.md, offline.json and "
                                                     "the curves, made if missing")
    parser.add_argument("--reps", type=int, default=REPS, help=f"bootstrap draws "
                                                               f"[default: {REPS}]")
    args = parser.parse_args(argv)
    try:
        if args.reps < 100:
            raise ReportError(f"--reps must be at least 100, got {args.reps}")
        print(report(Path(args.cells), Path(args.out), args.reps))
    except (ConfigError, OSError, ValueError) as e:
        print(f"{parser.prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
