"""The final return against updates per transition, β = 0 (SAC) and 0.05, from sweep folders
of one task that differ only in ``--grad_updates_per_step`` (bench/mechanism_suite.sh's cells):

    python bench/ratio_figure.py SWEEP_DIR... --out DIR   # DIR/ratio.md, DIR/ratio_TASK.png

Updates per transition = grad_updates_per_step / num_envs, read from each run's config.json.
Each ratio's GNC row is judged against its SAC row by ``verdict.compare_pair`` (Welch's t on the
final returns, Brown-Forsythe on their spread), the test the comparisons use.
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    import numpy as np
    from gnc_brax import stats, verdict
    from gnc_brax.mechanism_report import run_folders
    from gnc_brax.records import runlog
    p = argparse.ArgumentParser(prog="python bench/ratio_figure.py",
                                description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--where", default="", help="the machines, for the figure's title")
    args = p.parse_args()
    groups, env = {}, None
    for folder in args.folders:
        for run in run_folders(Path(folder)):
            info = runlog.read_run_config(run)
            config = info["config"]
            env = env or config["env"]
            if config["env"] != env:
                raise SystemExit(f"{run}: {config['env']}, not {env}: one task a figure")
            ratio = config["grad_updates_per_step"] / config["num_envs"]
            beta = info.get("sweep_run", {}).get("swept", {}).get("beta", info["hyper"]["beta"])
            label = f"gnc beta={beta:g}" + (" (SAC)" if beta == 0 else "")
            groups.setdefault(label, {}).setdefault(ratio, []).append(
                stats.run_score(runlog.read_metrics(run)))
    from gnc_brax.records import manifest
    out, png = Path(args.out), f"ratio_{env.replace('/', '_')}.png"
    manifest.claim_outputs(out, ["ratio.md", png])  # a user's file of those names: refused
    stats.plot_final_vs_param(out / png,
                              "updates per transition", groups,
                              f"{env}: final return against the update ratio"
                              + (f"\n({args.where})" if args.where else ""))
    sac, gnc = groups["gnc beta=0 (SAC)"], groups["gnc beta=0.05"]
    lines = [f"### {env}: final eval return against updates per transition", "",
             "| updates per transition | gnc β = 0.05 | sac (β = 0) | Welch p | return | "
             "Brown-Forsythe p | spread |", "|---|---|---|---|---|---|---|"]
    for ratio in sorted(set(sac) & set(gnc)):
        pair = verdict.compare_pair(gnc[ratio], sac[ratio])
        cell = lambda v: (lambda s: f"{s['mean']:.1f} [{s['mean'] - s['ci95']:.1f}, "
                                    f"{s['mean'] + s['ci95']:.1f}]")(stats.mean_ci(v))
        lines.append(f"| {ratio:g} | {cell(gnc[ratio])} | {cell(sac[ratio])} | "
                     f"{pair['p_return']:.3f} | {pair['return']} | {pair['p_spread']:.3f} | "
                     f"{pair['spread']} |")
    text = "\n".join(lines) + "\n"
    runlog.atomic_write(out / "ratio.md", text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
