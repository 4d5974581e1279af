"""A uniform random policy's return on each task: the lower reference of the cross-task view's
normalized scores (``gnc_brax.cross_task``).

    python bench/random_scores.py point_mass drift ... --json measurements/random_scores.json

Each task: ``--envs`` envs, each env's first whole episode of uniform actions in [-1, 1]
(``offline.collect``'s random reference, the one the datasets record), at the task's own
episode length; the mean and its 95% CI. An existing file is updated task by task.
"""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def random_return(env_name: str, num_envs: int, seed: int) -> dict:
    import jax
    import numpy as np
    from envs import get_spec, make
    from envs.wrappers import VecEnv
    from gnc_brax.acting import collect
    from gnc_brax.offline.collect import finished_return, uniform_actions
    from gnc_brax.stats import mean_ci
    length = get_spec(env_name).episode_length
    env = make(env_name)
    venv = VecEnv(env, num_envs, length)
    act = uniform_actions(env.action_size)
    _, first = jax.jit(lambda k: collect(venv, act, None, k, length))(jax.random.PRNGKey(seed))
    first = np.asarray(first, np.float64)
    mean, finished = finished_return(first)
    s = mean_ci(first[np.isfinite(first)])
    return {"random": mean, "ci95": s["ci95"], "episodes": finished, "episode_length": length,
            "seed": seed}


def main() -> int:
    p = argparse.ArgumentParser(prog="python bench/random_scores.py",
                                description=__doc__.splitlines()[0])
    p.add_argument("envs", nargs="+")
    p.add_argument("--envs_per_task", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", required=True)
    args = p.parse_args()
    from gnc_brax.records.runlog import atomic_write
    path = Path(args.json)
    out = json.loads(path.read_text()) if path.exists() else {}
    for env in args.envs:
        t = time.perf_counter()
        out[env] = random_return(env, args.envs_per_task, args.seed)
        out[env]["command"] = (f"python bench/random_scores.py {env} --envs_per_task "
                               f"{args.envs_per_task} --seed {args.seed}")
        print(f"{env}: {out[env]['random']:.2f} ± {out[env]['ci95']:.2f} "
              f"({out[env]['episodes']} episodes, {time.perf_counter() - t:.0f} s)", flush=True)
        atomic_write(path, (json.dumps(out, indent=1, sort_keys=True) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
