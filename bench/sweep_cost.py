"""Issue 27 part 2: a sweep's wall time against one run of the same settings, from their folders.

    python bench/sweep_cost.py SINGLE_RUN_DIR SWEEP_DIR [--json cost.json]

``SINGLE_RUN_DIR``: a ``train.py`` run; ``SWEEP_DIR``: a sweep (or a comparison's cell) of the
same settings, its members under ``runs/``. Both times are from launch to the last epoch's end
(``wall_s``: compiles included, as a user waits), and per steady epoch (``epoch_s`` of every
epoch but the first, which waits for the compile). The goal (10 runs in at most 3x one run)
is checked on the total and per steady epoch, both printed: on a short run the total is
mostly compiling, and only the steady ratio says what a long sweep will cost. Unfinished folders are measured as far as they got, and said so.
"""
import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

GOAL = 3.0  # 10 runs in at most 3x the wall time of one


def timing(run_dir: Path) -> dict:
    from gnc_brax.records import runlog
    metrics = runlog.read_metrics(run_dir)
    if not metrics:
        raise SystemExit(f"sweep_cost: error: {run_dir} has no epochs recorded")
    steady = [m["epoch_s"] for m in metrics[1:]]
    return {"epochs": len(metrics), "env_steps": metrics[-1]["env_steps"],
            "wall_s": metrics[-1]["wall_s"], "compile_s": metrics[-1].get("compile_s"),
            "steady_epoch_s": sum(steady) / len(steady) if steady else None,
            "finished": runlog.is_finished(run_dir)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("single", type=Path)
    p.add_argument("sweep", type=Path)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    members = sorted(d for d in (args.sweep / "runs").iterdir() if d.is_dir())
    one, many = timing(args.single), timing(members[0])  # members share one program's clock
    result = {"single": one, "sweep": {**many, "runs": len(members),
                                       "finished": all(timing(d)["finished"] for d in members)},
              "total_ratio": many["wall_s"] / one["wall_s"]}
    if one["steady_epoch_s"] and many["steady_epoch_s"]:
        result["steady_ratio"] = many["steady_epoch_s"] / one["steady_epoch_s"]
    comparable = len(members) >= 10 and many["env_steps"] == one["env_steps"]
    result["goal_met"] = comparable and result["total_ratio"] <= GOAL
    result["steady_goal_met"] = comparable and result.get("steady_ratio", float("inf")) <= GOAL
    partial = "" if one["finished"] and result["sweep"]["finished"] else (
        " (not both finished: measured as far as they got)")
    print(f"{len(members)} runs: {many['wall_s']:.1f} s to {many['env_steps']} steps each; one run:"
          f" {one['wall_s']:.1f} s to {one['env_steps']}: {result['total_ratio']:.2f}x in wall "
          f"time" + (f", {result['steady_ratio']:.2f}x per steady epoch"
                     if "steady_ratio" in result else "") + partial)
    verdict = lambda ok: "met" if ok else "not met"
    compiled = (f" (the one run's {one['wall_s']:.0f} s are {one['compile_s'] / one['wall_s']:.0%}"
                f" compiling)" if one["compile_s"] else "")
    print(f"goal (10 runs <= {GOAL:g}x one run, same steps): {verdict(result['goal_met'])} in "
          f"total wall time{compiled}, {verdict(result['steady_goal_met'])} per steady epoch")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
