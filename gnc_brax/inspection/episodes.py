"""Deterministic episodes of a restored policy: the returns of many, the states of one."""
import dataclasses
from typing import Tuple

import numpy as np

from gnc_brax.inspection.run import InspectError, policy_of
from gnc_brax.run.runner import MEMORY_FRACTION, device_memory_bytes, tree_bytes


EVAL_COPIES = 4  # env states the evaluation's loop holds at once (carry, step, probe, reset)


def check_eval_memory(trainer, episodes: int) -> None:
    """``episodes`` parallel envs against the device's free memory, before anything compiles."""
    import jax
    env = trainer.eval_env or trainer.env
    per_env = tree_bytes(jax.eval_shape(env.reset, jax.random.PRNGKey(0)))
    need, have = EVAL_COPIES * episodes * per_env, device_memory_bytes()
    if have is not None and need > MEMORY_FRACTION * have:
        fits = max(1, int(MEMORY_FRACTION * have // (EVAL_COPIES * per_env)))
        raise InspectError(f"--episodes {episodes} needs about {need / 2**30:.1f} GiB for its "
                           f"parallel envs but the device has {have / 2**30:.1f} GiB free; give "
                           f"at most --episodes {fits}")


def evaluate_policy(trainer, params, key, episodes: int) -> Tuple[np.ndarray, np.ndarray]:
    """Per-episode (returns, lengths), exactly as the run's evaluations compute them."""
    import jax
    from gnc_brax.acting import evaluate  # lazy: mujoco
    check_eval_memory(trainer, episodes)

    @jax.jit
    def run(params, key):
        return evaluate(trainer.eval_env or trainer.env, policy_of(trainer, params), key,
                        episodes, trainer.episode_length)

    returns, lengths = jax.device_get(run(params, key))
    return np.asarray(returns), np.asarray(lengths).astype(int)


@dataclasses.dataclass(frozen=True)
class Episode:
    qpos: np.ndarray  # [length, nq]: the state after each env step
    qvel: np.ndarray
    rewards: np.ndarray  # [length]
    dt: float  # seconds per env step

    @property
    def length(self) -> int:
        return len(self.rewards)


def record_episode(trainer, params, reset_key) -> Episode:
    """One deterministic episode from ``reset_key``, as the joint positions and velocities of
    the MJX state after each step."""
    import jax
    import jax.numpy as jnp
    env, horizon = trainer.env, trainer.episode_length

    @jax.jit
    def run(params, key):
        policy = policy_of(trainer, params)

        def step(state):
            state = env.step(state, policy(state.obs))
            ps = state.pipeline_state  # MJX Data (Brax's MJX state is one too)
            return state, (ps.qpos, ps.qvel, state.reward, state.done)

        # The first step outside the scan: envs may add info entries on their first step, and
        # a scan's carry must keep one structure.
        state, first = step(env.reset(key))
        _, rest = jax.lax.scan(lambda s, _: step(s), state, None, length=horizon - 1)
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)

    if not hasattr(jax.eval_shape(env.reset, reset_key).pipeline_state, "qpos"):
        raise InspectError(f"{trainer.config.env}: its state has no joint positions to show")
    qpos, qvel, rewards, done = (np.asarray(x) for x in jax.device_get(run(params, reset_key)))
    ended = np.flatnonzero(done > 0)
    length = int(ended[0]) + 1 if len(ended) else horizon
    return Episode(qpos=qpos[:length], qvel=qvel[:length], rewards=rewards[:length],
                   dt=float(env.dt))

