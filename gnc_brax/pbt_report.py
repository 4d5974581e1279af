"""What a population-based training leaves (``gnc_brax.pbt``): ``summary.csv`` (one row per
member), ``pbt.json`` (the best member's lineage and the values its final state trained with,
epoch by epoch), ``curves.png`` and ``pbt_values.png`` (each explored value over time, per
member), and the printed table. A member that diverged is counted, and scores its last
evaluation, never dropped."""
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from gnc_brax import stats
from gnc_brax.pbt import ranking
from gnc_brax.records import runlog, schemas
from gnc_brax.records.members import run_status


def read(root: Path) -> dict:
    """pbt.json, through its schema."""
    return schemas.read_file(Path(root) / "pbt.json", schemas.PbtFile)


def lineage(records: Dict[str, List[dict]], best: str) -> List[dict]:
    """Whose training the final state of ``best`` is: segments ``{first_epoch, last_epoch,
    member}``, earliest first (a copy at epoch e hands over the state trained to e)."""
    segments, who, end = [], best, len(records[best])
    while end >= 1:
        copies = [int(m["epoch"]) for m in records[who][:end]
                  if "pbt_copied_from" in m and int(m["epoch"]) < end]
        start = copies[-1] + 1 if copies else 1
        segments.append({"first_epoch": start, "last_epoch": end, "member": who})
        if not copies:
            break
        who, end = records[who][copies[-1] - 1]["pbt_copied_from"], copies[-1]
    return segments[::-1]


def schedule(records: Dict[str, List[dict]], segments: List[dict], names) -> Dict[str, list]:
    """Per explored value, the value each epoch of the lineage trained with."""
    out = {name: [] for name in names}
    for seg in segments:
        for m in records[seg["member"]][seg["first_epoch"] - 1:seg["last_epoch"]]:
            for name in names:
                out[name].append(m.get(f"pbt_{name}"))
    return out


def summarize(root: Path, runs: Sequence, plan, title: str, print_fn=print) -> List[dict]:
    root = Path(root)
    records = {r.name: runlog.read_metrics(root / "runs" / r.name) for r in runs}
    diverged = {r.name: any(m.get("diverged") for m in records[r.name]) for r in runs}
    now = {r.name: run_status(root / "runs" / r.name).get("status") == "diverged" for r in runs}
    final = [stats.run_score(records[r.name]) for r in runs]
    order = ranking(final, [r.seed for r in runs], [not now[r.name] for r in runs])
    best = runs[order[0]].name
    rows = []
    for r, score in zip(runs, final):
        last = records[r.name][-1] if records[r.name] else {}
        row = {"member": r.name, "seed": r.seed}
        for name in plan.names:
            row[f"{name}_start"] = r.swept[name]
            row[f"{name}_end"] = last.get(f"pbt_{name}")
        row.update(copies=sum("pbt_copied_from" in m for m in records[r.name]),
                   diverged=int(diverged[r.name]), final_return=score, best=r.name == best)
        rows.append(row)
    runlog.atomic_write(root / "summary.csv", runlog.csv_bytes(rows))
    segments = lineage(records, best)
    values = schedule(records, segments, plan.names)
    population = stats.mean_ci(final)
    runlog.write_json(root / "pbt.json", {
        "every": plan.every, "explored": list(plan.names), "best": best,
        "best_return": final[order[0]], "population": population,
        "diverged": sum(diverged.values()), "lineage": segments, "schedule": values,
        "exploits": sum(row["copies"] for row in rows)})
    say(print_fn, title, plan, rows, population, best, final[order[0]], segments, values)
    x = {r.name: [m["env_steps"] for m in records[r.name]] for r in runs}
    stats.plot_curves(root / "curves.png", {
        r.name: {"x": x[r.name], "runs": [stats.padded_curve(records[r.name],
                                                             len(records[r.name]))]}
        for r in runs}, f"{title}, population-based training")
    plot_values(root / "pbt_values.png", records, plan.names, segments, title)
    return rows


def say(print_fn, title, plan, rows, population, best, best_return, segments, values):
    names = plan.names
    print_fn(f"population-based training, {title}: final eval return of {len(rows)} members "
             f"(a diverged member scores its last finite evaluation):")
    print_fn(f"{'member':>28} " + " ".join(f"{n + ' start':>11} {n + ' end':>11}" for n in names)
             + f" {'copies':>6} {'diverged':>8} {'final return':>12}")
    for row in rows:
        print_fn(f"{row['member']:>28} " + " ".join(
            f"{row[n + '_start']:>11.4g} {row[n + '_end']:>11.4g}" for n in names)
            + f" {row['copies']:>6} {row['diverged']:>8} {row['final_return']:>12.2f}"
            + (" (best)" if row["best"] else ""))
    low, high = population["mean"] - population["ci95"], population["mean"] + population["ci95"]
    print_fn(f"population: mean {population['mean']:.2f}, 95% CI [{low:.2f}, {high:.2f}]; "
             f"best {best_return:.2f} ({best})")
    print_fn("the best member's lineage: " + " -> ".join(
        f"{s['member']} (epochs {s['first_epoch']}-{s['last_epoch']})" for s in segments))
    for name in names:
        print_fn(f"its {name} by epoch: " + ", ".join(f"{v:.4g}" for v in values[name]))


def plot_values(path, records, names, segments, title) -> dict:
    """Each explored value against env steps, one step line per member; the best member's
    lineage in black."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 4.5), dpi=100,
                             squeeze=False)
    def steps(recs):  # each epoch's value from the epoch's start to its end
        ends = [m["env_steps"] for m in recs]
        ys = [m.get(f"pbt_{name}") for m in recs]
        return [0] + ends, ys + ys[-1:]

    for ax, name in zip(axes[0], names):
        for member, recs in records.items():
            ax.step(*steps(recs), where="post", lw=0.9, alpha=0.7, label=member)
        along = [m for s in segments
                 for m in records[s["member"]][s["first_epoch"] - 1:s["last_epoch"]]]
        ax.step(*steps(along), where="post", color="black", lw=2.2,
                label="best member's lineage")
        ax.set_xlabel("env steps")
        ax.set_ylabel(f"{name} in use (each epoch's)")
        ax.set_title(f"{title}: {name} per member")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return stats.drawn(fig, axes[0][0], path)
