"""Tiny MJX tasks of our own: they compile in seconds on a CPU, and a correct agent learns them
in a few thousand env steps. Tests and CI smoke runs use them.

The point mass's physics is MuJoCo's Euler step of its model (``assets/point_mass.xml``). MJX's
general pipeline traces some 3,700 operations per step for it (kinematics, inertia, actuation,
a Cholesky solve); ``pipeline="closed_form"`` does only the operations that touch its two slide
joints, the same ones in MJX's order, so its states equal MJX's bit for bit
(``tests/test_envs.py`` holds that) and the suite's programs compile in about half the time.
"""
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from envs.quiet import quiet_imports

with quiet_imports():
    from brax.envs.base import Env, PipelineEnv, State
    from brax.io import mjcf

ASSETS = Path(__file__).parent / "assets"


@struct.dataclass
class SlideState:
    """The point mass's physics state: positions and velocities of its two slide joints, under
    Brax's names (``q``, ``qd``) and MJX's (``qpos``, ``qvel``, which the episode viewer reads)."""
    q: jax.Array
    qd: jax.Array

    @property
    def qpos(self) -> jax.Array:
        return self.q

    @property
    def qvel(self) -> jax.Array:
        return self.qd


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
                 nan_reward_at: int = -1, pipeline: str = "closed_form", **kwargs):
        if pipeline not in ("closed_form", "mjx"):
            raise ValueError(f"pipeline {pipeline!r}: closed_form or mjx")
        model = mujoco.MjModel.from_xml_path(str(ASSETS / "point_mass.xml"))
        kwargs.setdefault("n_frames", 2)
        super().__init__(mjcf.load_model(model), backend="mjx", **kwargs)
        self._closed_form = pipeline == "closed_form"
        if self._closed_form:
            # What MJX's Euler step solves with, from the model: the inertia matrix (the
            # body's mass on both slide joints) plus timestep x damping, Cholesky-factored.
            timestep = jnp.float32(model.opt.timestep)
            damping = jnp.asarray(model.dof_damping, jnp.float32)
            inertia = jnp.diag(jnp.full((2,), model.body_mass[1], jnp.float32))
            self._damping, self._timestep = damping, timestep
            self._factor = jax.scipy.linalg.cho_factor(inertia + jnp.diag(timestep * damping))
        self._bound = bound
        self._start_radius = start_radius
        # For the non-finite tests: the reward turns NaN from this env step of an episode on.
        self._nan_reward_at = nan_reward_at

    def pipeline_init(self, q: jax.Array, qd: jax.Array):
        if not self._closed_form:
            return super().pipeline_init(q, qd)
        return SlideState(q=q, qd=qd)

    def pipeline_step(self, pipeline_state, action: jax.Array):
        if not self._closed_form:
            return super().pipeline_step(pipeline_state, action)
        q, qd = pipeline_state.q, pipeline_state.qd
        for _ in range(self._n_frames):
            # MJX's euler(): qfrc_smooth = passive (-damping qvel) + actuator (gear 1), the
            # damping implicit through the factor; then qvel, then qpos with the new qvel.
            force = -self._damping * qd + jnp.clip(action, -1.0, 1.0)
            qd = qd + jax.scipy.linalg.cho_solve(self._factor, force) * self._timestep
            q = q + qd * self._timestep
        return SlideState(q=q, qd=qd)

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


class Drift(Env):
    """The README's first example: a point on a line, ``x' = clip(x + 0.2 clip(a), -2, 2)``,
    reward ``1 - |x'|``, started uniformly in [-1, 1]; observation ``[x, 1]``.

    Its optimal Q is known in closed form (``tests/test_drift_theory.py``), which makes it the
    place to see what each GNC term does to a policy. Never terminates; the time limit truncates.
    """
    observation_size, action_size, backend = 2, 1, "none"

    def reset(self, rng: jax.Array) -> State:
        x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(x, self._obs(x), zero, zero, {}, {})

    def step(self, state: State, action: jax.Array) -> State:
        x = jnp.clip(state.pipeline_state + 0.2 * jnp.clip(action, -1.0, 1.0), -2.0, 2.0)
        return state.replace(pipeline_state=x, obs=self._obs(x), reward=1.0 - jnp.abs(x[0]))

    @staticmethod
    def _obs(x: jax.Array) -> jax.Array:
        return jnp.concatenate([x, jnp.ones(1)])
