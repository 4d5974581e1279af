"""Issue 51 part 4: a task's own solver settings against a faster preset, 5 seeds each, side by
side in one process: final returns (Welch's and Brown-Forsythe's tests, gnc_brax.verdict) and
training env steps/s by wall clock, each preset one vmapped sweep of gnc.

    python bench/solver_presets.py --env hopper --num_timesteps 5000000 --json $OUT/presets.json

Presets (solver iterations, line-search iterations): ``own`` is the XML's (Brax's hopper and
walker2d: 4 and MuJoCo's 50); ``playground`` is MuJoCo Playground's for its DM Control hopper,
walker and cheetah (4 and 10, or fewer); ``humanoid`` is Brax's humanoid's (1 and 4). Nothing
here changes a task for training: a preset is a copy of the env with its MJX model's options
replaced, handed to ``gnc_brax.sweep`` as the user's env object.
"""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

PRESETS = {"own": None, "playground": (4, 10), "humanoid": (1, 4)}


def with_solver(env, iterations: int, ls_iterations: int):
    """A copy of a Brax MJX env whose model solves with these iteration counts."""
    import copy
    ours = copy.copy(env)
    ours.sys = env.sys.tree_replace({"opt.iterations": iterations,
                                     "opt.ls_iterations": ls_iterations})
    return ours


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="hopper")
    p.add_argument("--presets", default="own,playground")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--num_envs", type=int, default=1024)
    p.add_argument("--num_timesteps", type=int, default=5_000_000)
    p.add_argument("--num_evals", type=int, default=10)
    p.add_argument("--impl", default="auto")
    p.add_argument("--extra", default="{}", help="JSON of further gnc_brax.sweep keywords")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    presets = args.presets.split(",")
    if unknown := [x for x in presets if x not in PRESETS]:
        p.error(f"unknown presets {unknown}; known: {list(PRESETS)}")
    import jax
    import gnc_brax
    from brax import envs as brax_envs
    from gnc_brax.stats import mean_ci, run_score
    from gnc_brax.verdict import compare_pair

    result = {"device": jax.devices()[0].device_kind, "settings": vars(args), "presets": {}}
    for name in presets:
        env = brax_envs.get_environment(args.env, backend="mjx")
        own = (int(env.sys.opt.iterations), int(env.sys.opt.ls_iterations))
        if PRESETS[name]:
            env = with_solver(env, *PRESETS[name])
        start = time.perf_counter()
        out = gnc_brax.sweep(env, seeds=args.seeds, num_envs=args.num_envs,
                             num_timesteps=args.num_timesteps, num_evals=args.num_evals,
                             impl=args.impl, print_fn=None, **json.loads(args.extra))
        wall = time.perf_counter() - start
        members = out["members"].values()
        scores = [run_score(m["metrics"]) for m in members]
        last = [m["metrics"][-1] for m in members]
        result["presets"][name] = {
            "iterations, ls_iterations": PRESETS[name] or own, "final_returns": scores,
            "summary": mean_ci(scores), "diverged": out["diverged"], "wall_s": wall,
            "env_steps_per_s_with_compile": args.seeds * args.num_timesteps / wall,
            "train_wall_s": [m.get("wall_s") for m in last]}
        print(f"{name:11s} {PRESETS[name] or own}: returns {mean_ci(scores)}  diverged "
              f"{len(out['diverged'])}  wall {wall:.0f} s", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2, default=float))
    if "own" in result["presets"]:
        base = result["presets"]["own"]["final_returns"]
        for name in presets[1:]:
            pair = compare_pair(result["presets"][name]["final_returns"], base)
            result["presets"][name]["against_own"] = pair
            print(f"{name} against own: {pair}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
