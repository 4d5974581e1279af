"""Acting in the vectorized envs: the deterministic evaluation, its keys, and the collection of
a policy's transitions (datasets). The training loop's own env step is in ``gnc_brax.loop``."""
from typing import Callable

import jax
import jax.numpy as jnp

from envs.quiet import quiet_imports
from envs.randomization import batched, batched_step
from envs.wrappers import VecEnv, with_structure
from envs import warp

with quiet_imports():
    from brax.envs.base import Env

EVAL_STREAM = 0xE7A1


def eval_key(seed_key: jax.Array, epoch: int) -> jax.Array:
    """The key of the evaluation after ``epoch`` epochs (1-based): a run's evaluations can be
    replayed from its seed alone, e.g. by ``train.py --eval``."""
    return jax.random.fold_in(jax.random.fold_in(seed_key, EVAL_STREAM), epoch)


def episode_starts(env: Env, key: jax.Array, num_envs: int, physics=None, drawn=None):
    """``num_envs`` start states drawn from ``key`` (with each env's own physics where
    ``physics``), in the structure a step gives them (``with_structure``: a loop carrying them
    never retraces), and the batched ``step(state, action)`` of these envs."""
    reset = batched(env, physics, env.reset, 1, drawn)
    batched_env_step = batched_step(env, physics)  # traced once for the probe and the loop
    step = lambda s, a: batched_env_step(drawn, s, a)
    state = reset(jax.random.split(key, num_envs))
    probe = jax.eval_shape(lambda s: step(s, jnp.zeros((num_envs, env.action_size))), state)
    return with_structure(state, probe), step


def evaluate(env: Env, policy, key: jax.Array, num_envs: int, episode_length: int,
             physics=None, drawn=None, lipschitz=None, report_overflow: bool = False):
    """Deterministic episodes in ``num_envs`` parallel envs, up to ``episode_length`` steps each.

    Stops as soon as every episode has ended, so early evaluations of falling robots are cheap.
    ``policy(obs) -> action``; ``physics``, ``drawn``: each env's own physics
    (``envs.randomization``). Returns per-episode (returns, lengths). With ``lipschitz(obs) ->
    [num_envs]`` (``mechanism.policy_lipschitz``) also the policy's smoothness on these
    episodes: the mean ``‖a_t - a_{t-1}‖₂`` and the mean and largest ``lipschitz`` over their
    states. With ``report_overflow`` (an env on Warp) that dict also holds ``physics_overflow``,
    Warp's capacity overflow bits over every episode (``envs.warp``).
    """
    state, step = episode_starts(env, key, num_envs, physics, drawn)

    def cond(carry):
        t, _, _, alive, _, _ = carry
        return (t < episode_length) & jnp.any(alive > 0)

    def body(carry):
        t, s, ret, alive, length, smooth = carry
        action = policy(s.obs)
        if lipschitz is not None:
            prev, change, changes, lip, lip_max = smooth
            moved = alive * (t > 0)
            change = change + moved * jnp.sqrt(jnp.sum((action - prev) ** 2, axis=-1))
            norm = lipschitz(s.obs)
            smooth = (action, change, changes + moved, lip + alive * norm,
                      jnp.maximum(lip_max, jnp.where(alive > 0, norm, 0.0)))
        s = step(s, action)
        ret = ret + alive * s.reward
        length = length + alive
        alive = alive * (1.0 - (s.done > 0))
        return t + 1, s, ret, alive, length, smooth

    zeros = jnp.zeros((num_envs,))
    smooth = () if lipschitz is None else (
        jnp.zeros((num_envs, env.action_size)), zeros, zeros, zeros, zeros)
    init = (jnp.zeros((), jnp.int32), state, zeros, jnp.ones((num_envs,)), zeros, smooth)
    _, final, returns, _, lengths, smooth = jax.lax.while_loop(cond, body, init)
    extra = {}
    if report_overflow:  # Warp's bits stay set until a reset, and evaluation never resets
        extra["physics_overflow"] = warp.any_overflow(final)
    if lipschitz is None:
        return (returns, lengths, extra) if extra else (returns, lengths)
    _, change, changes, lip, lip_max = smooth
    changes = jnp.sum(changes)  # none where every episode ended at its first step: NaN
    return returns, lengths, {**extra,
        "action_change": jnp.where(changes > 0, jnp.sum(change) / jnp.maximum(changes, 1.0),
                                   jnp.nan),
        "policy_lipschitz": jnp.sum(lip) / jnp.sum(lengths),
        "policy_lipschitz_max": jnp.max(lip_max)}


def collect(venv: VecEnv, act: Callable, params, key, num_steps: int):
    """``num_steps`` vectorized steps of ``act(params, obs, key)``: the transitions [T, n] and
    each env's first-episode return [n] (NaN where it did not end), an unbiased estimate of the
    policy's return (later episodes of short-lived policies are over-represented)."""
    def step(carry, xs):
        k, t = xs
        env_state, first_return, first_open = carry
        env_state, tr, done, ep_return = venv.step(env_state,
                                                   act(params, env_state.core.obs, k))
        done = done & (t < num_steps)  # the last period's steps past num_steps are cut
        first_return = jnp.where(first_open & done, ep_return, first_return)
        return (env_state, first_return, first_open & ~done), tr

    period = min(num_steps, venv.episode_length)
    periods = -(-num_steps // period)

    def one_period(carry, xs):
        # Fresh start states once per episode length, as training draws them once per epoch.
        k, p = xs
        k_starts, k_steps = jax.random.split(k)
        env_state, first_return, first_open = carry
        carry = (venv.redraw_starts(env_state, k_starts), first_return, first_open)
        return jax.lax.scan(step, carry, (jax.random.split(k_steps, period),
                                          p * period + jnp.arange(period)))

    k_reset, k_periods = jax.random.split(key)
    n = venv.num_envs
    carry = (venv.reset(k_reset), jnp.zeros(n), jnp.ones(n, bool))
    (_, first_return, first_open), rows = jax.lax.scan(
        one_period, carry, (jax.random.split(k_periods, periods), jnp.arange(periods)))
    rows = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:num_steps], rows)
    return rows, jnp.where(first_open, jnp.nan, first_return)
