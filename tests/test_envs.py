"""The registry's sizes are the envs' own, and its errors list what exists."""
import jax
import pytest

import envs
from envs import REGISTRY, UnknownEnvError, get_spec


def _size_cases():
    """Every env; of the 25 DM Control tasks, the tests' one by default and the rest (a model
    build and a traced reset each, ~1 s) with the slow tests."""
    from envs import playground
    for name in REGISTRY:
        slow = name.startswith(playground.PREFIX) and name != "dmc/CartpoleBalance"
        yield pytest.param(name, marks=[pytest.mark.slow] if slow else [])


@pytest.mark.parametrize("name", list(_size_cases()))
def test_registry_sizes_match_the_env(name):
    from envs import playground
    if name.startswith(playground.PREFIX) and not playground.installed():
        pytest.skip("MuJoCo Playground is not installed (the playground extra)")
    env = envs.make(name)
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
    spec = get_spec(name)
    assert obs.shape == (spec.obs_size,)
    assert env.action_size == spec.action_size


def test_unknown_env_lists_the_available_ones():
    from envs import playground
    with pytest.raises(UnknownEnvError) as err:
        get_spec("humanoid_v9")
    for name in REGISTRY:
        if not name.startswith(playground.PREFIX):
            assert name in str(err.value)
    assert "dmc/TASK" in str(err.value) and "--list_envs" in str(err.value)


def test_every_playground_dm_control_task_is_listed():
    mujoco_playground = pytest.importorskip("mujoco_playground", reason="the playground extra")
    from envs import playground
    assert set(mujoco_playground.dm_control_suite.ALL_ENVS) == set(playground.SIZES)
    assert all(get_spec(playground.PREFIX + t).episode_length ==
               mujoco_playground.dm_control_suite.get_default_config(t).episode_length
               for t in playground.SIZES)


@pytest.mark.parametrize("n_frames", [2, 3])
def test_point_mass_closed_form_is_mjx_bit_for_bit(n_frames):
    """The closed-form point mass against MJX's general pipeline on the same model: 64 envs,
    80 steps of random actions, some outside the control range, many leaving the disc."""
    import numpy as np

    def trajectory(env, key):
        def one_env(key):
            def step(state, k):
                state = env.step(state, jax.random.uniform(k, (2,), minval=-1.5, maxval=1.5))
                return state, (state.pipeline_state.qpos, state.pipeline_state.qvel, state.obs,
                               state.reward, state.done)
            first = env.reset(key)
            return first.obs, jax.lax.scan(step, first, jax.random.split(key, 80))[1]
        return jax.device_get(jax.jit(jax.vmap(one_env))(jax.random.split(key, 64)))

    key = jax.random.PRNGKey(3)
    closed = trajectory(envs.make("point_mass", n_frames=n_frames), key)
    mjx = trajectory(envs.make("point_mass_mjx", n_frames=n_frames), key)
    for got, want in zip(jax.tree_util.tree_leaves(closed), jax.tree_util.tree_leaves(mjx)):
        np.testing.assert_array_equal(got, want)
    done = mjx[1][4]
    assert 0.1 < done.any(axis=1).mean() < 0.9  # some leave the disc (terminate), some don't
    assert np.abs(mjx[1][1]).max() > 1.0  # and they move


def test_humanoid_drops_the_cube_feature():
    assert get_spec("humanoid").action_cube is False
    assert all(get_spec(n).action_cube for n in ("ant", "halfcheetah", "hopper", "walker2d"))


def test_successive_episodes_start_from_new_states():
    """A 3-step time limit, start states redrawn every 6 steps (as the loop does every epoch):
    each env's episodes start from states that all differ, and together from more than
    num_envs of them; the draw depends on the key alone."""
    import jax.numpy as jnp
    import numpy as np
    from envs.wrappers import VecEnv
    venv = VecEnv(envs.make("point_mass"), 4, 3)
    zeros = jnp.zeros((4, 2))

    @jax.jit
    def starts_of_episodes(key):
        def one_epoch(state, epoch):
            state = venv.redraw_starts(state, venv.redraw_key(key, epoch))

            def one_step(state, _):
                state, _, done, _ = venv.step(state, zeros)
                return state, (done, state.core.obs)

            return jax.lax.scan(one_step, state, None, length=6)

        state = venv.reset(key)
        first = state.core.obs
        state, (done, obs) = jax.lax.scan(one_epoch, state, jnp.arange(1, 4))
        return first, done.reshape(18, 4), obs.reshape(18, 4, 4), state

    key = jax.random.PRNGKey(0)
    first, done, obs, state = starts_of_episodes(key)
    assert np.all(np.asarray(state.next_start) == 2)  # two episodes begun since the last draw
    done, obs = np.asarray(done), np.asarray(obs).round(6)
    assert done.sum() == 4 * 6  # an episode every 3 steps
    for i in range(4):
        env_starts = [tuple(np.asarray(first[i]).round(6))] + [tuple(o) for o in obs[done[:, i], i]]
        assert len(set(env_starts)) == len(env_starts) == 7
    assert len({tuple(o) for o in obs[done]}) == 24 > 4
    np.testing.assert_array_equal(obs, np.asarray(starts_of_episodes(key)[2]).round(6))


def step_traces(env, config, **make_train_args):
    """How often ``env.step`` is traced while the training programs (init, prefill, epoch) are
    lowered, and then with the evaluation lowered too. Lowering only, no compile."""
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    traced = []
    step = env.step

    def counted(state, action):
        traced.append(action.shape)
        return step(state, action)

    env.step = counted
    trainer = make_train(config, env=env, **make_train_args)
    shape = jax.jit(trainer.init).lower(jax.random.PRNGKey(0), make_hyper("gnc", {})).out_info
    for name in ("prefill", "train_epoch"):
        jax.jit(getattr(trainer, name)).lower(shape)
    training = len(traced)
    jax.jit(trainer.evaluate).lower(shape)
    return training, len(traced)


def test_the_env_step_is_traced_once_for_every_program_that_steps_it():
    """Start-up (issue 27 part 5): init's structure probe, the prefill and the training epoch
    step the same envs with one jitted batched step, so MJX's step (about 2 s for humanoid) is
    traced once, not once per program; the evaluation's envs (another batch) trace theirs once
    for its probe and its loop."""
    from gnc_brax.config import TrainConfig
    config = TrainConfig(env="point_mass", num_envs=4, batch_size=8, num_eval_envs=2,
                         buffer_size=64, learning_starts=8, num_timesteps=32, num_evals=2,
                         hidden_size=8)
    assert step_traces(envs.make("point_mass"), config) == (1, 2)
