"""``make_offline_train(config, env)``: ``init(key, hyper)`` and ``epoch(state, data)``, pure and
jittable. An epoch is ``eval_every`` updates in a ``lax.scan``, each on a uniform minibatch of the
dataset, then deterministic episodes in the vectorized MJX env. The dataset is an argument, not
part of the state: a vmapped sweep shares one copy of it (``in_axes=None``).
"""
import dataclasses
from typing import Any, Callable, Dict

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import get_spec
from envs.wrappers import Transition, evaluate
from gnc_brax.datasets import Dataset
from gnc_brax.offline import bcq, iql, td3_bc
from gnc_brax.offline.common import Algorithm
from gnc_brax.offline.config import OfflineConfig, OfflineHyper

ALGORITHMS = {"gnc-bc": td3_bc.make, "td3-bc": td3_bc.make, "iql": iql.make, "bcq": bcq.make}
STD_EPS = 1e-3  # TD3+BC's state normalization: (s - mean) / (std + 1e-3)
EVAL_STREAM = 0x0FF1  # evaluation keys derive from the seed alone, as online


@struct.dataclass
class OfflineData:
    batch: Transition  # every transition, observations already normalized, [N, ...]
    obs_mean: jax.Array
    obs_std: jax.Array


@struct.dataclass
class OfflineState:
    params: Any  # the algorithm's networks, targets and optimizer states
    key: jax.Array
    updates: jax.Array  # int32
    epochs: jax.Array  # int32, finished epochs (= evaluations)
    hyper: OfflineHyper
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


def eval_key(seed_key, epoch):
    return jax.random.fold_in(jax.random.fold_in(seed_key, EVAL_STREAM), epoch)


def resolve(config: OfflineConfig) -> OfflineConfig:
    """Fills what defaults to the env's: the episode length and (gnc-bc) the a³ critic input."""
    spec = get_spec(config.env)
    return dataclasses.replace(
        config, episode_length=config.episode_length or spec.episode_length,
        action_cube=spec.action_cube if config.action_cube is None else config.action_cube)


@dataclasses.dataclass(frozen=True)
class OfflineTrainer:
    config: OfflineConfig
    algorithm: Algorithm
    env: Any
    init: Callable  # (key, hyper) -> OfflineState; key = PRNGKey(seed)
    epoch: Callable  # (state, data) -> (state, metrics)
    policy_fn: Callable  # (state, data, obs, key) -> action
    trace_counts: Dict[str, int]


def make_offline_train(config: OfflineConfig, env, obs_size: int,
                       action_size: int) -> OfflineTrainer:
    config = resolve(config)
    algo = ALGORITHMS[config.algo](config, obs_size, action_size)
    trace_counts = {"epoch": 0}

    def init(key, hyper):
        k_params, k_run = jax.random.split(key)
        return OfflineState(params=algo.init(k_params, hyper), key=k_run,
                            updates=jnp.zeros((), jnp.int32), epochs=jnp.zeros((), jnp.int32),
                            hyper=hyper, seed_key=key)

    def policy_fn(state, data, obs, key):
        return algo.act(state.params, state.hyper, (obs - data.obs_mean) / data.obs_std, key)

    def update(state, data):
        key, k_batch, k_update = jax.random.split(state.key, 3)
        size = data.batch.reward.shape[0]
        idx = jax.random.randint(k_batch, (config.batch_size,), 0, size)
        batch = jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0), data.batch)
        params, metrics = algo.update(state.params, state.hyper, batch, k_update, state.updates)
        return state.replace(params=params, key=key, updates=state.updates + 1), metrics

    def epoch(state, data):
        trace_counts["epoch"] += 1
        state, metrics = jax.lax.scan(lambda s, _: update(s, data), state, None,
                                      length=config.eval_every)
        out = jax.tree_util.tree_map(jnp.mean, metrics)
        epochs = state.epochs + 1
        k_env, k_act = jax.random.split(eval_key(state.seed_key, epochs))
        returns, lengths = evaluate(env, lambda obs: policy_fn(state, data, obs, k_act), k_env,
                                    config.num_eval_envs, config.episode_length)
        out.update(eval_return=jnp.mean(returns), eval_return_std=jnp.std(returns),
                   eval_length=jnp.mean(lengths), updates=state.updates, epoch=epochs)
        return state.replace(epochs=epochs), out

    return OfflineTrainer(config=config, algorithm=algo, env=env, init=init, epoch=epoch,
                          policy_fn=policy_fn, trace_counts=trace_counts)
