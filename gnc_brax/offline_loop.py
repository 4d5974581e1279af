"""``make_offline_train(config, env)``: ``init(key, hyper)`` and ``epoch(state, data)``, pure and
jittable, for any offline agent (``gnc_brax.agents``). An epoch is ``eval_every`` updates in a
``lax.scan``, each on a uniform minibatch of the dataset and guarded against non-finite values
as online, then deterministic episodes in the vectorized MJX env. The dataset is an argument,
not part of the state: a vmapped sweep shares one copy of it (``in_axes=None``).
"""
import dataclasses
from typing import Any, Callable, Dict, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import get_spec
from gnc_brax import agents
from gnc_brax.acting import eval_key, evaluate
from gnc_brax.agents.base import Agent
from gnc_brax.offline_config import OfflineConfig
from gnc_brax.types import Dataset, Transition
from gnc_brax.updates import (describe_nonfinite, freeze_diverged, guard, health_names,
                              record_nonfinite)

STD_EPS = 1e-3  # TD3+BC's state normalization: (s - mean) / (std + 1e-3)


@struct.dataclass
class OfflineData:
    batch: Transition  # every transition, observations already normalized, [N, ...]
    obs_mean: jax.Array
    obs_std: jax.Array


@struct.dataclass
class OfflineState:
    agent: Any  # the agent's networks, targets and optimizer states
    key: jax.Array
    updates: jax.Array  # int32
    epochs: jax.Array  # int32, finished epochs (= evaluations)
    nonfinite_updates: jax.Array  # int32, updates skipped for NaN/inf (--on_nonfinite skip)
    nonfinite_step: jax.Array  # int32, the update of the first NaN/inf, -1 if none (stop)
    nonfinite_what: jax.Array  # int32 bit mask of ``OfflineTrainer.health_names``
    hyper: Any  # the agent family's ``Hyper``
    seed_key: jax.Array  # PRNGKey(seed)


def to_device(data: Dataset, normalize: bool) -> OfflineData:
    obs = data.observations.astype(np.float64)
    mean = obs.mean(0) if normalize else np.zeros(data.obs_size)
    std = obs.std(0) + STD_EPS if normalize else np.ones(data.obs_size)
    scale = lambda x: ((x - mean) / std).astype(np.float32)
    batch = Transition(obs=scale(data.observations), action=data.actions, reward=data.rewards,
                       next_obs=scale(data.next_observations),
                       terminated=data.terminals.astype(np.float32),
                       truncated=data.timeouts.astype(np.float32))
    return jax.device_put(OfflineData(batch, mean.astype(np.float32), std.astype(np.float32)))


def resolve(config: OfflineConfig) -> OfflineConfig:
    """Fills what defaults to the env's: the episode length and (gnc-bc) the a³ critic input."""
    spec = get_spec(config.env)
    return dataclasses.replace(
        config, episode_length=config.episode_length or spec.episode_length,
        action_cube=spec.action_cube if config.action_cube is None else config.action_cube)


@dataclasses.dataclass(frozen=True)
class OfflineTrainer:
    config: OfflineConfig
    agent: Agent
    env: Any
    health_names: Tuple[str, ...]  # the non-finite quantities, in the order of the mask's bits
    init: Callable  # (key, hyper) -> OfflineState; key = PRNGKey(seed)
    epoch: Callable  # (state, data) -> (state, metrics)
    updates: Callable  # (state, data, n) -> state after n updates, no evaluation (a timing)
    policy_fn: Callable  # (state, data, obs, key) -> action
    trace_counts: Dict[str, int]

    def describe_nonfinite(self, mask: int) -> str:
        return describe_nonfinite(mask, self.health_names)


def make_offline_train(config: OfflineConfig, env, obs_size: int,
                       action_size: int) -> OfflineTrainer:
    config = resolve(config)
    agent = agents.family(config.algo).make(config.algo, config, obs_size, action_size)
    names = health_names(*agent.health)
    skip = config.on_nonfinite == "skip"
    trace_counts = {"epoch": 0}

    def init(key, hyper):
        k_params, k_run = jax.random.split(key)
        zero = jnp.zeros((), jnp.int32)
        return OfflineState(agent=agent.init(k_params, hyper), key=k_run, updates=zero,
                            epochs=zero, nonfinite_updates=zero,
                            nonfinite_step=jnp.full((), -1, jnp.int32), nonfinite_what=zero,
                            hyper=hyper, seed_key=key)

    def policy_fn(state, data, obs, key):
        return agent.act(state.agent, state.hyper, (obs - data.obs_mean) / data.obs_std, key)

    def update(state, data):
        key, k_batch, k_update = jax.random.split(state.key, 3)
        size = data.batch.reward.shape[0]
        idx = jax.random.randint(k_batch, (config.batch_size,), 0, size)
        batch = jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0), data.batch)
        new, metrics, (losses, gradients) = agent.update(state.agent, state.hyper, batch,
                                                         k_update, state.updates)
        new, finite, mask = guard(new, state.agent, losses, gradients, skip)
        state = state.replace(agent=new, key=key, updates=state.updates + 1)
        if skip:
            state = state.replace(nonfinite_updates=state.nonfinite_updates + (~finite))
        else:
            state = record_nonfinite(state, finite, mask, state.updates)
        return state, metrics

    def epoch(state, data):
        trace_counts["epoch"] += 1
        start = state
        state, metrics = jax.lax.scan(lambda s, _: update(s, data), state, None,
                                      length=config.eval_every)
        state = freeze_diverged(start, state, ("agent",), agent.saved(state.agent),
                                len(names) - 1, state.updates, stop=not skip)
        out = jax.tree_util.tree_map(jnp.nanmean if skip else jnp.mean, metrics)
        epochs = state.epochs + 1
        k_env, k_act = jax.random.split(eval_key(state.seed_key, epochs))
        returns, lengths = evaluate(env, lambda obs: policy_fn(state, data, obs, k_act), k_env,
                                    config.num_eval_envs, config.episode_length)
        out.update(eval_return=jnp.mean(returns), eval_return_std=jnp.std(returns),
                   eval_length=jnp.mean(lengths), updates=state.updates, epoch=epochs,
                   nonfinite_updates=state.nonfinite_updates,
                   nonfinite_step=state.nonfinite_step, nonfinite_what=state.nonfinite_what)
        return state.replace(epochs=epochs), out

    def updates(state, data, n):
        return jax.lax.scan(lambda s, _: update(s, data), state, None, length=n)[0]

    return OfflineTrainer(config=config, agent=agent, env=env, health_names=names, init=init,
                          epoch=epoch, updates=updates, policy_fn=policy_fn,
                          trace_counts=trace_counts)
