"""Tiny MJX tasks of our own: they compile in seconds on a CPU, and a correct agent learns them
in a few thousand env steps. Tests and CI smoke runs use them."""
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco

from envs.quiet import quiet_imports

with quiet_imports():
    from brax.envs.base import PipelineEnv, State
    from brax.io import mjcf

ASSETS = Path(__file__).parent / "assets"


class PointMass(PipelineEnv):
    """A point mass on a plane, pushed by two motors towards the origin.

    Reward per step is ``1 - |x| / bound``: 1 at the goal, 0 at the edge, never negative, so
    ending an episode early never pays. The episode terminates when the mass leaves the disc of
    radius ``bound`` (a true termination, no bootstrap), and is truncated by the time limit
    otherwise. A random policy drifts and scores far less than one
    that holds the mass at the origin.
    """

    def __init__(self, bound: float = 1.5, start_range: float = 0.8, nan_reward_at: int = -1,
                 **kwargs):
        model = mujoco.MjModel.from_xml_path(str(ASSETS / "point_mass.xml"))
        kwargs.setdefault("n_frames", 2)
        super().__init__(mjcf.load_model(model), backend="mjx", **kwargs)
        self._bound = bound
        self._start_range = start_range
        # For the non-finite tests: the reward turns NaN from this env step of an episode on.
        self._nan_reward_at = nan_reward_at

    def reset(self, rng: jax.Array) -> State:
        q = jax.random.uniform(rng, (2,), minval=-self._start_range, maxval=self._start_range)
        pipeline_state = self.pipeline_init(q, jnp.zeros(2))
        zero = jnp.zeros(())
        return State(pipeline_state, self._obs(pipeline_state), zero, zero,
                     {"distance": jnp.linalg.norm(q)}, {"t": jnp.zeros((), jnp.int32)})

    def step(self, state: State, action: jax.Array) -> State:
        pipeline_state = self.pipeline_step(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        distance = jnp.linalg.norm(pipeline_state.q)
        reward = 1.0 - distance / self._bound
        t = state.info["t"] + 1
        if self._nan_reward_at >= 0:
            reward = jnp.where(t >= self._nan_reward_at, jnp.nan, reward)
        done = (distance > self._bound).astype(jnp.float32)
        return state.replace(pipeline_state=pipeline_state, obs=self._obs(pipeline_state),
                             reward=reward, done=done, metrics={"distance": distance},
                             info={"t": t})

    @staticmethod
    def _obs(pipeline_state) -> jax.Array:
        return jnp.concatenate([pipeline_state.q, pipeline_state.qd])
