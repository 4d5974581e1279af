"""The summary of many runs (a sweep, seeds, an offline sweep): ``summary.csv``, a printed
table, learning curves and the final score against the first swept value. Statistics are over
every seed: a diverged seed scores its last finite evaluation and is counted, never dropped."""
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from gnc_brax import stats
from gnc_brax.records import runlog
from gnc_brax.records.members import run_status

LABELS = {"eval_return": "eval return", "normalized_score": "normalized score"}
PREFIX = {"eval_return": "", "normalized_score": "score_"}  # summary.csv's column names
PLOT_NAME = {"eval_return": "return", "normalized_score": "normalized_score"}


def summarize(root: Path, runs: Sequence, axes, title: str, *, x_field: str = "env_steps",
              scores: Sequence[str] = ("eval_return",), print_fn=print) -> List[dict]:
    """One row per setting of the swept values: seeds, diverged, and per score its mean, std
    and 95% CI over the seeds. The curves and the plot show the last of ``scores`` that is
    finite (an offline dataset without reference returns has no normalized score)."""
    names = [n for n, _ in axes]
    groups: Dict[Tuple, list] = {}
    for r in runs:
        groups.setdefault(tuple(r.swept[n] for n in names), []).append(r)
    folders = {r.name: Path(root) / "runs" / r.name for r in runs}
    metrics = {r.name: runlog.read_metrics(folders[r.name]) for r in runs}
    plotted = [s for s in scores if all(np.isfinite(stats.run_score(m, s))
                                        for m in metrics.values())] or [scores[0]]
    y = plotted[-1]
    rows, curves = [], {}
    for values, members in groups.items():
        row = dict(zip(names, values))
        row["seeds"] = len(members)
        row["diverged"] = sum(run_status(folders[r.name]).get("status") == "diverged"
                              for r in members)
        for score in scores:
            s = stats.mean_ci([stats.run_score(metrics[r.name], score) for r in members])
            p = PREFIX.get(score, score + "_")
            row.update({f"{p}mean": s["mean"], f"{p}std": s["std"],
                        f"{p}ci95_low": s["mean"] - s["ci95"],
                        f"{p}ci95_high": s["mean"] + s["ci95"]})
        rows.append(row)
        label = ", ".join(f"{n}={v:g}" for n, v in zip(names, values)) or title
        longest = max((metrics[r.name] for r in members), key=len)
        curves[label] = {"x": [line[x_field] for line in longest],
                         "runs": [stats.padded_curve(metrics[r.name], len(longest), y)
                                  for r in members]}
    runlog.atomic_write(Path(root) / "summary.csv", runlog.csv_bytes(rows))
    for score in scores:
        p = PREFIX.get(score, score + "_")
        print_fn(f"final {LABELS.get(score, score)} over all seeds, {title} (a diverged seed "
                 f"scores its last finite evaluation):")
        print_fn(" ".join(f"{n:>10}" for n in names)
                 + f" {'seeds':>5} {'diverged':>8} {'mean':>10} {'std':>9} {'95% CI':>21}")
        for row in rows:
            print_fn(" ".join(f"{row[n]:>10g}" for n in names)
                     + f" {row['seeds']:>5} {row['diverged']:>8} {row[p + 'mean']:>10.2f} "
                     f"{row[p + 'std']:>9.2f} "
                     f"[{row[p + 'ci95_low']:>9.2f}, {row[p + 'ci95_high']:>9.2f}]")
    stats.plot_curves(Path(root) / "curves.png", curves, title,
                      xlabel=x_field.replace("_", " "), ylabel=LABELS.get(y, y))
    if names:
        by_rest: Dict[str, Dict[float, List[float]]] = {}
        for values, members in groups.items():
            label = ", ".join(f"{n}={v:g}" for n, v in zip(names[1:], values[1:]))
            by_rest.setdefault(label, {})[values[0]] = [stats.run_score(metrics[r.name], y)
                                                        for r in members]
        stats.plot_final_vs_param(Path(root) / f"{PLOT_NAME.get(y, y)}_vs_{names[0]}.png",
                                  names[0], by_rest, title, quantity=f"final {LABELS.get(y, y)}")
    return rows
