"""The table of issue 43's measurement (``bench/pbt_cpu.sh``): per task, population-based
training against the plain sweep of the same 8 members, over the repeats: the best member's
final return, the population's mean final return, the best member's final β.

    python bench/pbt_table.py measurements/pbt-cpu [--json OUT.json]

A diverged member scores its last finite evaluation and is counted. Welch's t between the two
modes' repeats (``gnc_brax.verdict.compare_pair``)."""
import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gnc_brax import stats  # noqa: E402
from gnc_brax.records import runlog  # noqa: E402
from gnc_brax.verdict import compare_pair  # noqa: E402


def repeat(folder: Path) -> dict:
    runs = sorted(p for p in (folder / "runs").iterdir() if p.is_dir())
    records = {p.name: runlog.read_metrics(p) for p in runs}
    finals = {name: stats.run_score(recs) for name, recs in records.items()}
    best = max(finals, key=lambda n: finals[n])
    return {"best": finals[best], "population": float(sum(finals.values()) / len(finals)),
            "best_beta": records[best][-1].get("pbt_beta", runlog.read_config(
                folder / "runs" / best)["hyper"]["beta"]),
            "diverged": sum(any(m.get("diverged") for m in recs) for recs in records.values()),
            "members": len(runs), "wall_s": runlog.read_status(folder).get("wall_s")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("results")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    out, lines = {}, []
    lines.append("| task | mode | repeats | best member's final return | population's mean final "
                 "return | best member's final β | diverged | wall s per repeat |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for task_dir in sorted(p for p in Path(args.results).iterdir() if p.is_dir()):
        task = {}
        for mode in ("pbt", "plain"):
            reps = [repeat(d) for d in sorted(task_dir.glob(f"{mode}-*"))
                    if d.is_dir() and (d / "summary.csv").exists()]
            if not reps:
                continue
            task[mode] = reps
            ci = {k: stats.mean_ci([r[k] for r in reps]) for k in ("best", "population")}
            fmt = lambda s: f"{s['mean']:.2f} [{s['mean'] - s['ci95']:.2f}, {s['mean'] + s['ci95']:.2f}]"
            betas = ", ".join(f"{r['best_beta']:.3g}" for r in reps)
            lines.append(f"| {task_dir.name} | {mode} | {len(reps)} | {fmt(ci['best'])} | "
                         f"{fmt(ci['population'])} | {betas} | "
                         f"{sum(r['diverged'] for r in reps)} of {sum(r['members'] for r in reps)} | "
                         f"{sum(r['wall_s'] or 0 for r in reps) / len(reps):.0f} |")
        if "pbt" in task and "plain" in task:
            for k in ("best", "population"):
                pair = compare_pair([r[k] for r in task["pbt"]], [r[k] for r in task["plain"]])
                task[f"{k}_pbt_minus_plain"] = pair
                lines.append(f"| {task_dir.name} | pbt − plain, {k} | | {pair['diff']:+.2f}, "
                             f"Welch p {pair['p_return']:.3g} ({pair['return']}) | | | | |")
        out[task_dir.name] = task
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
