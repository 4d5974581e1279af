"""Replay buffer on the device: a ring of fixed-shape arrays, one row per transition."""
import jax
import jax.numpy as jnp
from flax import struct

from envs.wrappers import Transition

BYTES_PER_FLOAT = 4


@struct.dataclass
class ReplayState:
    data: Transition  # arrays with a leading capacity axis
    position: jax.Array  # next row to write (int32)
    size: jax.Array  # rows holding data (int32)


def transition_bytes(obs_size: int, action_size: int) -> int:
    """obs, next_obs, action, reward, terminated, truncated, all float32."""
    return BYTES_PER_FLOAT * (2 * obs_size + action_size + 3)


def buffer_bytes(capacity: int, obs_size: int, action_size: int) -> int:
    return capacity * transition_bytes(obs_size, action_size)


def init(capacity: int, obs_size: int, action_size: int) -> ReplayState:
    z = lambda *shape: jnp.zeros((capacity,) + shape, jnp.float32)
    data = Transition(obs=z(obs_size), action=z(action_size), reward=z(), next_obs=z(obs_size),
                      terminated=z(), truncated=z())
    return ReplayState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def insert(state: ReplayState, batch: Transition) -> ReplayState:
    """Writes ``n`` rows at the ring position. The capacity is a multiple of ``n``, so a batch
    never wraps around the end."""
    n = batch.reward.shape[0]
    capacity = state.data.reward.shape[0]
    data = jax.tree_util.tree_map(
        lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x.astype(buf.dtype),
                                                           state.position, axis=0),
        state.data, batch)
    return ReplayState(data, (state.position + n) % capacity, jnp.minimum(state.size + n, capacity))


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Transition:
    idx = jax.random.randint(key, (batch_size,), 0, state.size)
    return jax.tree_util.tree_map(lambda buf: jnp.take(buf, idx, axis=0), state.data)
