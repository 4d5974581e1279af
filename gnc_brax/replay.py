"""Replay buffer on the device: a ring of fixed-shape arrays, one row per transition."""
import jax
import jax.numpy as jnp
from flax import struct

from gnc_brax.types import Transition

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


# Shards: with data parallelism the rows are split over ``shards`` devices in equal contiguous
# blocks, and each block is a ring of its own, fed by that device's envs and sampled by that
# device alone. Every function below works on the [shards, rows/shards, ...] view, whose
# leading axis follows the devices, so XLA keeps inserts and samples local (a flat ring with a
# dynamic write position would make it gather the whole buffer onto every device). Position and
# size count rows per shard; with one shard this is the plain ring.

def _blocks(x: jax.Array, shards: int) -> jax.Array:
    return x.reshape((shards, x.shape[0] // shards) + x.shape[1:])


def _flat(x: jax.Array) -> jax.Array:
    return x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])


def insert(state: ReplayState, batch: Transition, shards: int = 1) -> ReplayState:
    """Writes ``n`` rows (``n / shards`` into each shard, in env order: shard d takes the rows
    of the d-th block of envs) at the ring position. The capacity is a multiple of ``n``, so a
    write never wraps around the end."""
    n = batch.reward.shape[0] // shards
    capacity = state.data.reward.shape[0] // shards
    data = jax.tree_util.tree_map(
        lambda buf, x: _flat(jax.lax.dynamic_update_slice_in_dim(
            _blocks(buf, shards), _blocks(x.astype(buf.dtype), shards), state.position, axis=1)),
        state.data, batch)
    return ReplayState(data, (state.position + n) % capacity, jnp.minimum(state.size + n, capacity))


def _rows(buf: jax.Array, idx: jax.Array, shards: int) -> jax.Array:
    """Each shard's rows at ``idx`` [shards, n] -> [shards, n, ...]. One shard is a plain
    gather: the vmapped gather of its [1, rows, ...] view reads the same rows, but after it
    XLA's CPU compiler can no longer write the epoch's next insert in place and copies the
    whole buffer three times per env step (its GPU compiler does not)."""
    if shards == 1:
        return jnp.take(buf, idx[0], axis=0)[None]
    return jax.vmap(lambda b, i: jnp.take(b, i, axis=0))(_blocks(buf, shards), idx)


def sample(state: ReplayState, key: jax.Array, batch_size: int, shards: int = 1) -> Transition:
    """``batch_size / shards`` rows drawn uniformly from each shard's written rows."""
    idx = jax.random.randint(key, (shards, batch_size // shards), 0, state.size)
    return jax.tree_util.tree_map(lambda buf: _flat(_rows(buf, idx, shards)), state.data)


def sample_many(state: ReplayState, key: jax.Array, num_batches: int, batch_size: int,
                shards: int = 1) -> Transition:
    """``num_batches`` batches at once (leading axes [num_batches, batch_size]): one index
    draw and one gather for all the updates of an env step, each batch drawn as ``sample``
    draws one (``batch_size / shards`` rows from each shard)."""
    per = batch_size // shards
    idx = jax.random.randint(key, (shards, num_batches * per), 0, state.size)

    def one(buf):
        rows = _rows(buf, idx, shards)  # [shards, num_batches * per, ...]
        rows = rows.reshape((shards, num_batches, per) + rows.shape[2:])
        rows = jnp.swapaxes(rows, 0, 1)  # [num_batches, shards, per, ...]
        return rows.reshape((num_batches, batch_size) + rows.shape[3:])

    return jax.tree_util.tree_map(one, state.data)
