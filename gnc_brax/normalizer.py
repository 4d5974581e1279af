"""Running mean and variance of observations (parallel Welford), applied before every network."""
import jax
import jax.numpy as jnp
from flax import struct

STD_EPS = 1e-6
CLIP = 10.0


@struct.dataclass
class NormalizerState:
    mean: jax.Array
    var: jax.Array
    count: jax.Array


def init(obs_size: int) -> NormalizerState:
    return NormalizerState(jnp.zeros(obs_size), jnp.ones(obs_size), jnp.zeros(()))


def update(state: NormalizerState, obs: jax.Array) -> NormalizerState:
    n = obs.shape[0]
    batch_mean = jnp.mean(obs, axis=0)
    batch_var = jnp.var(obs, axis=0)
    total = state.count + n
    delta = batch_mean - state.mean
    mean = state.mean + delta * n / total
    m2 = state.var * state.count + batch_var * n + delta ** 2 * state.count * n / total
    return NormalizerState(mean, m2 / total, total)


def apply(state: NormalizerState, obs: jax.Array, enabled: bool) -> jax.Array:
    if not enabled:
        return obs
    return jnp.clip((obs - state.mean) / jnp.sqrt(state.var + STD_EPS), -CLIP, CLIP)
