"""Vectorized training env: episode limit and auto-reset that keep the true final observation.

Brax's ``AutoResetWrapper`` overwrites ``obs`` with the reset observation, so a learner that
reads ``next_obs`` after a time-limit truncation bootstraps from the wrong state. Here every step
returns a ``Transition`` whose ``next_obs`` is the observation the env really reached, and
separate ``terminated`` (no bootstrap) and ``truncated`` (bootstrap) flags.

Brax's wrapper also restarts every episode of an env from the one state drawn at ``reset``.
Here each env holds ``start_slots`` start states, drawn anew by ``redraw_starts`` (the training
loop calls it once per epoch: one vectorized reset of ``num_envs * start_slots`` states), and
its successive episodes take them in turn. A reset per finished episode would cost a vectorized
reset every step.
"""
import functools
from typing import Any, Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from envs import warp
from envs.quiet import quiet_imports
from envs.randomization import Physics, batched_step
from gnc_brax.types import Transition

with quiet_imports():
    from brax.envs.base import Env, State


@struct.dataclass
class VecEnvState:
    core: State  # the current state of every env (already reset where an episode ended)
    starts: State  # [num_envs, start_slots]: the start states of each env's next episodes
    next_start: jax.Array  # int32 [num_envs]: episodes begun since the draw (slot = mod slots)
    steps: jax.Array  # env steps into the current episode, int32 [num_envs]
    episode_return: jax.Array  # undiscounted return of the running episode [num_envs]
    physics: Any = None  # each env's randomized physics (envs.randomization), else None
    overflow: Any = None  # on Warp: the OR of every step's capacity overflow bits (envs.warp)


def with_structure(reset_state: State, stepped_state: State) -> State:
    """``reset_state``'s values in ``stepped_state``'s tree structure.

    Some envs add keys to ``info`` or ``metrics`` on their first step; a loop carrying the reset
    state would then change its pytree structure and retrace. Entries that exist only after a
    step start as zeros.
    """
    known = {jax.tree_util.keystr(path): leaf
             for path, leaf in jax.tree_util.tree_flatten_with_path(reset_state)[0]}

    def pick(path, leaf):
        old = known.get(jax.tree_util.keystr(path))
        if old is not None and old.shape == leaf.shape and old.dtype == leaf.dtype:
            return old
        return jnp.zeros(leaf.shape, leaf.dtype)  # ``stepped_state`` may be shapes only

    merged = jax.tree_util.tree_map_with_path(pick, stepped_state)
    zeros = lambda x: jnp.zeros(x.shape, x.dtype)
    return merged.replace(reward=zeros(stepped_state.reward), done=zeros(stepped_state.done))


def _select(mask: jax.Array, on_true, on_false):
    def one(a, b):
        m = jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)
    return jax.tree_util.tree_map(one, on_true, on_false)


START_SLOTS = 2  # start states each env holds between two draws
START_STREAM = 0x5EED
PHYSICS_STREAM = 0x5E75  # randomization_fn's key: from the reset's, apart from the starts'


class VecEnv:
    """``num_envs`` copies of a Brax env, stepped in lockstep on the device."""

    def __init__(self, env: Env, num_envs: int, episode_length: int,
                 start_slots: int = START_SLOTS,
                 physics: Optional[Physics] = None):
        self.env = env
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.action_size = env.action_size
        self.start_slots = start_slots
        self.physics = physics  # randomization_fn's per-env physics, drawn at reset
        self._step = batched_step(env, physics)  # traced once for all programs that step
        self.on_warp = warp.physics_of(env) is not None

    def _draw(self, key: jax.Array, count: int, drawn=None) -> State:
        return self._draw_keys(jax.random.split(key, count), drawn)

    def _draw_keys(self, keys: jax.Array, drawn=None) -> State:
        """One reset per key; with per-env physics the keys are env 0's, env 1's, ... of the
        first num_envs, then again for the next (the layouts ``reset`` and ``redraw_starts``
        use), each reset with its env's physics."""
        if self.physics is None:
            return jax.vmap(self.env.reset)(keys)
        count = keys.shape[0]
        if count == self.num_envs * (1 + self.start_slots):  # reset: the cores, then the slots
            cores = self._draw_keys(keys[:self.num_envs], drawn)
            slots = self._draw_keys(keys[self.num_envs:], drawn)
            return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), cores, slots)
        per_env = keys.reshape((self.num_envs, count // self.num_envs) + keys.shape[1:])
        reset = lambda ks: jax.vmap(self.env.reset)(ks)
        states = self.physics.per_env(reset, 1)(drawn, per_env)
        return jax.tree_util.tree_map(lambda x: x.reshape((count,) + x.shape[2:]), states)

    def reset(self, key: jax.Array) -> VecEnvState:
        """The envs' first states and their start slots, drawn as one vectorized reset (two
        resets of different batch sizes would each be compiled). The step is only traced for
        the structure it returns, never compiled here."""
        k_core, k_starts = jax.random.split(key)
        drawn = (None if self.physics is None
                 else self.physics.draw(jax.random.fold_in(key, PHYSICS_STREAM)))
        n, k = self.num_envs, self.start_slots
        keys = jnp.concatenate([jax.random.split(k_core, n), jax.random.split(k_starts, n * k)])
        both = self._draw_keys(keys, drawn)
        state = jax.tree_util.tree_map(lambda x: x[:n], both)
        probe = jax.eval_shape(lambda s: self._step(drawn, s, jnp.zeros((n, self.action_size))),
                               state)
        state = with_structure(state, probe)
        starts = jax.tree_util.tree_map(lambda x: x[n:].reshape((n, k) + x.shape[1:]), both)
        slots = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct((n, k) + x.shape[1:], x.dtype), state)
        return VecEnvState(core=state, starts=with_structure(starts, slots),
                           next_start=jnp.zeros((n,), jnp.int32),
                           steps=jnp.zeros((n,), jnp.int32),
                           episode_return=jnp.zeros((n,)), physics=drawn,
                           overflow=warp.any_overflow(state) if self.on_warp else None)

    def redraw_starts(self, state: VecEnvState, key: jax.Array) -> VecEnvState:
        """New start states for every env's next episodes; the running episodes go on."""
        n, k = self.num_envs, self.start_slots
        drawn = jax.tree_util.tree_map(lambda x: x.reshape((n, k) + x.shape[1:]),
                                       self._draw(key, n * k, state.physics))
        return state.replace(starts=with_structure(drawn, state.starts),
                             next_start=jnp.zeros_like(state.next_start))

    def redraw_key(self, seed_key: jax.Array, epoch) -> jax.Array:
        """The key of the start states drawn for ``epoch``: from the seed and the epoch alone, so
        a resumed run draws what the uninterrupted one drew."""
        return jax.random.fold_in(jax.random.fold_in(seed_key, START_STREAM), epoch)

    def step(self, state: VecEnvState, action: jax.Array
             ) -> Tuple[VecEnvState, Transition, jax.Array, jax.Array]:
        """Returns the new state, the transition, and per env (done, return of the finished episode)."""
        nxt = self._step(state.physics, state.core, action)
        steps = state.steps + 1
        terminated = (nxt.done > 0).astype(jnp.float32)
        truncated = jnp.where(steps >= self.episode_length, 1.0 - terminated, 0.0)
        done = (terminated + truncated) > 0
        transition = Transition(obs=state.core.obs, action=action, reward=nxt.reward,
                                next_obs=nxt.obs, terminated=terminated, truncated=truncated)
        episode_return = state.episode_return + nxt.reward
        core = _select(done, self._next_start(state), nxt.replace(done=jnp.zeros_like(nxt.done)))
        new_state = VecEnvState(core=core, starts=state.starts,
                                next_start=state.next_start + done.astype(jnp.int32),
                                steps=jnp.where(done, 0, steps),
                                episode_return=jnp.where(done, 0.0, episode_return),
                                physics=state.physics,
                                overflow=(state.overflow | warp.any_overflow(nxt))
                                if self.on_warp else None)
        return new_state, transition, done, episode_return


    def _next_start(self, state: VecEnvState) -> State:
        """Each env's start slot ``next_start mod start_slots``, chosen by selects along the env
        axis (no gather across envs, so data-parallel envs stay on their devices)."""
        slot = state.next_start % self.start_slots
        take = lambda k: jax.tree_util.tree_map(lambda x: x[:, k], state.starts)
        return functools.reduce(lambda acc, k: _select(slot == k, take(k), acc),
                                range(1, self.start_slots), take(0))
