import jax
import jax.numpy as jnp
import numpy as np

from gnc_brax.types import Transition
from gnc_brax import normalizer, replay
from gnc_brax.config import TrainConfig
from gnc_brax.run.runner import estimate_buffer_bytes


def _batch(n, start):
    v = jnp.arange(start, start + n, dtype=jnp.float32)
    return Transition(obs=v[:, None] * jnp.ones((1, 3)), action=v[:, None] * jnp.ones((1, 2)),
                      reward=v, next_obs=v[:, None] * jnp.ones((1, 3)) + 0.5,
                      terminated=jnp.zeros(n), truncated=jnp.ones(n))


def test_ring_insert_wraps_and_sample_reads_only_written_rows():
    state = replay.init(8, 3, 2)
    state = replay.insert(state, _batch(4, 0))
    assert int(state.size) == 4 and int(state.position) == 4
    drawn = replay.sample(state, jax.random.PRNGKey(0), 256)
    assert set(np.asarray(drawn.reward).tolist()) <= {0.0, 1.0, 2.0, 3.0}
    np.testing.assert_array_equal(drawn.next_obs[:, 0], drawn.obs[:, 0] + 0.5)
    state = replay.insert(state, _batch(4, 4))
    state = replay.insert(state, _batch(4, 8))  # overwrites the oldest rows
    assert int(state.size) == 8 and int(state.position) == 4
    np.testing.assert_array_equal(state.data.reward, [8, 9, 10, 11, 4, 5, 6, 7])
    np.testing.assert_array_equal(state.data.truncated, np.ones(8))


def test_buffer_estimate_is_what_gets_allocated():
    config = TrainConfig(env="point_mass", num_envs=16, buffer_size=1000, batch_size=16,
                         learning_starts=16, num_timesteps=10_000, num_evals=2)
    state = replay.init(992, 4, 2)
    allocated = sum(x.nbytes for x in jax.tree_util.tree_leaves(state.data))
    assert estimate_buffer_bytes(config) == allocated
    # humanoid at 1e6 transitions: about 2 GB, as the brief says
    big = TrainConfig(env="humanoid", num_envs=1000, buffer_size=1_000_000)
    assert 1.9e9 < estimate_buffer_bytes(big) < 2.1e9


def test_running_normalizer_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (5, 17, 64)]
    state = normalizer.init(4)
    for c in chunks:
        state = normalizer.update(state, jnp.asarray(c, jnp.float32))
    everything = np.concatenate(chunks)
    np.testing.assert_allclose(state.mean, everything.mean(0), rtol=1e-5)
    np.testing.assert_allclose(state.var, everything.var(0), rtol=1e-4)
    out = normalizer.apply(state, jnp.asarray(everything, jnp.float32), True)
    np.testing.assert_allclose(np.mean(out, 0), 0.0, atol=1e-4)


def test_sharded_ring_keeps_each_block_of_envs_in_its_own_shard():
    """2 shards of 4 rows: shard d holds only the rows of env block d, each shard is a ring of
    its own, and a sample draws half the batch from each."""
    state = replay.init(8, 3, 2)
    for start in (0, 4, 8):  # envs 0-1 write start, start+1; envs 2-3 write start+2, start+3
        state = replay.insert(state, _batch(4, start), shards=2)
    assert int(state.size) == 4 and int(state.position) == 2  # per shard
    np.testing.assert_array_equal(state.data.reward, [8, 9, 4, 5, 10, 11, 6, 7])
    drawn = np.asarray(replay.sample(state, jax.random.PRNGKey(1), 64, shards=2).reward)
    assert set(drawn[:32]) <= {4, 5, 8, 9} and set(drawn[32:]) <= {6, 7, 10, 11}
    assert len(set(drawn[:32])) == 4 and len(set(drawn[32:])) == 4


def test_replay_shards_must_split_the_envs_and_the_batch():
    import train
    assert train.main(["--env", "point_mass", "--num_envs", "16", "--replay_shards", "3"]) == 2
    assert train.main(["--env", "point_mass", "--num_envs", "16", "--batch_size", "66",
                       "--replay_shards", "4"]) == 2


def test_all_batches_of_a_step_drawn_at_once_keep_each_shards_share():
    """``sample_many`` draws G batches in one gather; each batch takes ``batch / shards`` rows
    from each shard's written rows, in shard order, as G calls of ``sample`` would."""
    state = replay.init(16, 3, 2)
    state = replay.insert(state, _batch(4, 0), shards=2)  # shard 0 gets rows 0-1, shard 1 2-3
    many = replay.sample_many(state, jax.random.PRNGKey(3), 5, 6, shards=2)
    assert many.reward.shape == (5, 6) and many.obs.shape == (5, 6, 3)
    rewards = np.asarray(many.reward)
    assert set(rewards[:, :3].ravel().tolist()) <= {0.0, 1.0}  # first half: shard 0
    assert set(rewards[:, 3:].ravel().tolist()) <= {2.0, 3.0}  # second half: shard 1
    assert len(set(map(tuple, rewards.tolist()))) > 1  # the batches differ from each other
    np.testing.assert_array_equal(many.next_obs[..., 0], many.obs[..., 0] + 0.5)


def _replay_sized_copies(config) -> int:
    """Copies of a replay-sized array in the compiled (donated) training epoch."""
    import re
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    trainer = make_train(config)
    state = jax.eval_shape(lambda k: trainer.prefill(trainer.init(k, make_hyper("gnc", {}))),
                           jax.random.PRNGKey(0))
    rows = state.replay.data.reward.shape[0]
    hlo = jax.jit(trainer.train_epoch, donate_argnums=0).lower(state).compile().as_text()
    return len(re.findall(rf"= f32\[([0-9,]*,)?{rows}(,[0-9]+)*\]\S* copy\(", hlo))


def test_the_epoch_updates_the_replay_buffer_in_place():
    """Sampling right after the insert must leave XLA free to write the buffer in place: the
    vmapped gather of the one-shard view made it copy every field three times per env step
    (hopper's epoch 1.20-1.72x as fast without them on a 2-core CPU at 1e6 rows;
    bench/replay_gather.py, BENCHMARKS.md)."""
    config = TrainConfig(env="point_mass", num_envs=16, buffer_size=4000, batch_size=32,
                         learning_starts=32, steps_per_epoch=4, hidden_size=16,
                         num_timesteps=32 + 2 * 4 * 16, num_evals=2, num_eval_envs=4)
    assert _replay_sized_copies(config) == 0
