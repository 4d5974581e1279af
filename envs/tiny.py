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

    The mass starts on a ring of radius ``start_radius``. Reward per step is
    ``0.5 (1 - |x| / bound) + 0.5 exp(-(|x| / 0.2)^2)``: a dense pull towards the goal plus a
    sharp bonus at it; 1 at the goal, never negative, so ending an episode early never pays.
    The episode terminates when the mass leaves the disc of radius ``bound`` (a true
    termination, no bootstrap), and is truncated by the time limit otherwise. Random actions
    leave the mass near its start (about 20 per 100-step episode); holding it at the origin
    scores close to 100.
    """

    def __init__(self, bound: float = 1.5, start_radius: tuple = (0.7, 1.0),
                 nan_reward_at: int = -1, **kwargs):
        model = mujoco.MjModel.from_xml_path(str(ASSETS / "point_mass.xml"))
        kwargs.setdefault("n_frames", 2)
        super().__init__(mjcf.load_model(model), backend="mjx", **kwargs)
        self._bound = bound
        self._start_radius = start_radius
        # For the non-finite tests: the reward turns NaN from this env step of an episode on.
        self._nan_reward_at = nan_reward_at

    def reset(self, rng: jax.Array) -> State:
        k_radius, k_angle = jax.random.split(rng)
        radius = jax.random.uniform(k_radius, (), minval=self._start_radius[0],
                                    maxval=self._start_radius[1])
        angle = jax.random.uniform(k_angle, (), maxval=2 * jnp.pi)
        q = radius * jnp.array([jnp.cos(angle), jnp.sin(angle)])
        pipeline_state = self.pipeline_init(q, jnp.zeros(2))
        zero = jnp.zeros(())
        return State(pipeline_state, self._obs(pipeline_state), zero, zero,
                     {"distance": jnp.linalg.norm(q)}, {"t": jnp.zeros((), jnp.int32)})

    def step(self, state: State, action: jax.Array) -> State:
        pipeline_state = self.pipeline_step(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        distance = jnp.linalg.norm(pipeline_state.q)
        reward = 0.5 * (1.0 - distance / self._bound) + 0.5 * jnp.exp(-(distance / 0.2) ** 2)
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
