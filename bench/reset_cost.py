"""The cost of fresh start states: an epoch's env steps with them against Brax-style fixed ones.

    python bench/reset_cost.py --env hopper --num_envs 64 --steps 200

Both programs scan ``--steps`` vectorized env steps under random actions (``--episode_length``
short, so envs restart often). ``fixed``: every episode of an env restarts from one state (what
Brax's ``AutoResetWrapper`` and our wrapper before issue 14 did). ``fresh``: our ``VecEnv``, one
``redraw_starts`` per epoch (a vectorized reset of ``num_envs * start_slots`` states) and the
slot select at every auto-reset. Prints the fastest of ``--repeats`` timings of each.
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from breakdown import timed  # noqa: E402  (bench/ is on the path as the script's folder)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="hopper")
    p.add_argument("--num_envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=200, help="vectorized env steps per epoch")
    p.add_argument("--episode_length", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    import jax
    import jax.numpy as jnp
    from envs import make
    from envs.wrappers import VecEnv

    class FixedStarts(VecEnv):
        def _next_start(self, state):
            return jax.tree_util.tree_map(lambda x: x[:, 0], state.starts)

    def epoch_fn(venv, redraw):
        def epoch(state, key):
            if redraw:
                state = venv.redraw_starts(state, key)

            def step(state, k):
                action = jax.random.uniform(k, (args.num_envs, venv.action_size), minval=-1,
                                            maxval=1)
                return venv.step(state, action)[0], None

            return jax.lax.scan(step, state, jax.random.split(key, args.steps))[0]
        return jax.jit(epoch)

    env = make(args.env)
    key = jax.random.PRNGKey(0)
    times = {}
    for name, cls, redraw in (("fixed", FixedStarts, False), ("fresh", VecEnv, True)):
        venv = cls(env, args.num_envs, args.episode_length)
        times[name] = timed(epoch_fn(venv, redraw), venv.reset(key), key, repeats=args.repeats)
    redraw = jax.jit(VecEnv(env, args.num_envs, args.episode_length).redraw_starts)
    state = VecEnv(env, args.num_envs, args.episode_length).reset(key)
    times["redraw alone"] = timed(redraw, state, key, repeats=args.repeats)
    print(f"{args.env}, {args.num_envs} envs, {args.steps} steps per epoch, episodes of "
          f"{args.episode_length} steps, device {jax.devices()[0].device_kind}")
    for name, t in times.items():
        print(f"  {name:>13}: {t:.4f} s per epoch")
    print(f"  fresh / fixed: {times['fresh'] / times['fixed']:.3f}")


if __name__ == "__main__":
    main()
