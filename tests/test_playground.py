"""MuJoCo Playground's DM Control tasks (``--env dmc/...``) on the cheapest one, CartpoleBalance:
one compiled epoch with no retrace, truncation at the time limit with the true final
observation, learning above the random policy, and the one-line error without the extra."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train
from envs import playground

pytestmark = [pytest.mark.skipif(not playground.installed(),
                                 reason="MuJoCo Playground is not installed (the playground "
                                        "extra: pip install -e \".[test,playground]\")"),
              pytest.mark.xdist_group("test_playground")]  # its trained run: made once
TASK = "dmc/CartpoleBalance"
HORIZON = 200  # a shorter time limit than the task's 1000 steps: a CPU learns it in a minute
SMALL = dict(env=TASK, num_envs=16, batch_size=128, hidden_size=64, num_eval_envs=16,
             buffer_size=40000, learning_starts=400, episode_length=HORIZON,
             grad_updates_per_step=8, normalize_obs=True)


def uniform_random_return(env, episodes=64):
    """The floor to beat: uniform random actions in [-1, 1], as the evaluation runs them."""
    from gnc_brax.acting import evaluate
    key = jax.random.PRNGKey(123)

    def policy(obs):
        seed = jnp.sum(obs * 1e3).astype(jnp.int32)
        return jax.random.uniform(jax.random.fold_in(key, seed),
                                  (obs.shape[0], env.action_size), minval=-1, maxval=1)

    returns, lengths = jax.jit(lambda k: evaluate(env, policy, k, episodes, HORIZON))(key)
    assert np.all(np.asarray(lengths) == HORIZON)  # no early end: only the time limit
    return float(jnp.mean(returns))


SEEDS = (0, 1, 2)  # one seed's final return ranges 144 to 197 here (2026-12-21): judge the median


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    from gnc_brax.config import TrainConfig, default_hyper
    from gnc_brax.run.runner import train_run
    return [train_run(TrainConfig(**SMALL, algo="gnc", num_timesteps=32000, num_evals=4,
                                  seed=seed), default_hyper("gnc"),
                      tmp_path_factory.mktemp("dmc") / f"seed{seed}", print_fn=lambda _: None)
            for seed in SEEDS]


@pytest.mark.slow
def test_gnc_learns_cartpole_balance_well_above_random(learned):
    random_return = uniform_random_return(learned[0]["trainer"].env)
    finals = [run["metrics"][-1]["eval_return"] for run in learned]
    # At most 200 (upright, centred and still at every step); random actions score ~115.
    assert 90 < random_return < 140, random_return
    median = float(np.median(finals))
    assert median > 175 and median > random_return + 35, (finals, random_return)
    assert all(run["trainer"].trace_counts["epoch"] == 1 for run in learned)  # one trace each


def test_the_state_keeps_its_structure_so_the_epoch_compiles_once():
    """An env's ``info`` may gain entries after its first step (the known retrace trap;
    CartpoleBalance's does not, one planted in the adapter is caught): the state out of init,
    prefill and two epochs has one structure, shapes, dtypes and weak types, which is what
    jit's cache keys on. Traced only (no compile); the learning run above also counts the
    epoch's real traces."""
    from gnc_brax.config import TrainConfig, make_hyper
    from gnc_brax.loop import make_train
    trainer = make_train(TrainConfig(**SMALL, algo="gnc", num_timesteps=3072, num_evals=3))
    avals = lambda tree: (jax.tree_util.tree_structure(tree), [
        (x.shape, x.dtype, x.weak_type) for x in jax.tree_util.tree_leaves(tree)])
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), make_hyper("gnc", {}))
    seen = [avals(state)]
    state = jax.eval_shape(trainer.prefill, state)
    seen.append(avals(state))
    for _ in range(2):
        state, metrics = jax.eval_shape(trainer.epoch, state)
        seen.append(avals(state))
    assert all(s == seen[0] for s in seen[1:])
    # jit caches traces on exactly those: the second epoch reused the first one's.
    assert trainer.trace_counts["epoch"] == 1 and "eval_return" in metrics


def test_every_episode_end_is_a_truncation_at_the_time_limit_with_the_true_final_obs():
    """Three envs, a 7-step limit, 15 steps: truncated exactly at steps 7 and 14, never
    terminated; the transition's next_obs is the state reached (not the reset one)."""
    import envs
    from envs.wrappers import VecEnv
    env = envs.make(TASK)
    venv = VecEnv(env, 3, 7)
    state = jax.jit(venv.reset)(jax.random.PRNGKey(0))
    step, env_step = jax.jit(venv.step), jax.jit(env.step)
    push = jnp.ones((3, env.action_size))
    for t in range(1, 16):
        before = state
        state, tr, done, _ = step(state, push)
        assert np.all(np.asarray(tr.terminated) == 0)
        assert np.all(np.asarray(tr.truncated) == float(t % 7 == 0)), t
        assert np.all(np.asarray(done) == (t % 7 == 0))
        reached = env_step(jax.tree_util.tree_map(lambda x: x[0], before.core), push[0])
        np.testing.assert_allclose(np.asarray(tr.next_obs[0]), np.asarray(reached.obs),
                                   rtol=1e-5, atol=1e-6)
        if t % 7 == 0:  # the next episode starts afresh, the transition kept the true end
            assert not np.allclose(np.asarray(state.core.obs), np.asarray(tr.next_obs))


def test_a_dmc_env_without_the_extra_is_one_line_and_exit_2(monkeypatch, capsys):
    monkeypatch.setattr(playground, "installed", lambda: False)
    assert train.main(["--env", TASK, "--num_envs", "16"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'pip install -e ".[playground]"' in err, err


@pytest.mark.slow  # an MJX compile of its own: a minute on 2 cores
def test_a_playground_object_built_as_its_users_build_it_trains(tmp_path):
    """Issue 42 part 1: `gnc_brax.train(registry.load('CartpoleBalance'), ...)`, no override
    (Playground 0.2 builds it on MuJoCo Warp), crashed in the env wrapper. It is rebuilt on MJX's
    JAX implementation: its first steps equal those of the env built with impl 'jax'."""
    import gnc_brax
    from mujoco_playground import registry
    # Its own short episodes (a time limit it records; a keyword may not contradict it).
    env = registry.load("CartpoleBalance", config_overrides={"episode_length": 20})
    assert str(env._config.impl) != "jax"  # what makes this test the user's case
    ours = playground.on_jax(env)
    ref = registry.load("CartpoleBalance", config_overrides={"impl": "jax"})
    actions = jnp.linspace(-1, 1, 8)[:, None]
    for built in (ours, ref):
        state = jax.jit(built.reset)(jax.random.PRNGKey(3))
        step = jax.jit(built.step)
        for a in actions:
            state = step(state, a)
        built.final_obs = np.asarray(state.obs)
    np.testing.assert_array_equal(ours.final_obs, ref.final_obs)
    assert str(env._config.impl) != "jax"  # the user's object is left as it was
    _, params, metrics = gnc_brax.train(env, num_envs=4, num_timesteps=512, num_evals=2,
                                        batch_size=16, grad_updates_per_step=1, hidden_size=16,
                                        num_eval_envs=2, learning_starts=64, buffer_size=1024,
                                        out=str(tmp_path / "run"), print_fn=None)
    assert np.isfinite(metrics["eval_return"])
    from gnc_brax.records import runlog
    info = runlog.read_config(tmp_path / "run")
    assert info["config"]["episode_length"] == 20
    # Issue 54: such a run could not be evaluated or resumed from the CLI. Its folder says how
    # to build the object again (data, not code); a new process, which never saw the object,
    # evaluates it and resumes it with a raised budget.
    assert info["env_build"] == {"suite": "CartpoleBalance",
                                 "config_overrides": {"episode_length": 20}}
    # (Issue 53: nothing of the object outlives gnc_brax.train: this process is that one.)
    assert train.main(["--eval", str(tmp_path / "run"), "--episodes", "2"]) == 0
    assert train.main(["--resume", str(tmp_path / "run"), "--num_timesteps", "768",
                       "--compile_cache", ""]) == 0
    assert [m["epoch"] for m in runlog.read_metrics(tmp_path / "run")] == [1, 2, 3]


def test_a_playground_objects_own_config_is_the_runs():
    """Issue 54: ``registry.load("CartpoleBalance", config_overrides={"episode_length": 50})``
    trained and evaluated 1000-step episodes (config.json: episode_length null). Its own
    episode length is the run's, recorded; a keyword that contradicts it is refused, and an
    ``action_repeat`` the run would not honour is refused too."""
    from mujoco_playground import registry
    from gnc_brax.api import env_of
    from gnc_brax.config import ConfigError
    from gnc_brax.request import from_keywords
    env = registry.load("CartpoleBalance", config_overrides={"episode_length": 50})
    _, spec = env_of(env)
    assert from_keywords(spec, dict(num_envs=4)).config.episode_length == 50
    assert from_keywords(spec, dict(num_envs=4, episode_length=50)).config.episode_length == 50
    with pytest.raises(ConfigError, match="--episode_length 1000 contradicts .*own config "
                                          r"\(episode_length 50\)"):
        from_keywords(spec, dict(episode_length=1000))
    repeated = registry.load("CartpoleBalance", config_overrides={"action_repeat": 2})
    with pytest.raises(ConfigError, match="action_repeat is 2"):
        env_of(repeated)


def test_playgrounds_brax_sac_config_is_taken_under_its_names():
    """Issue 54: Playground's ``brax_sac_config`` (its settings for Brax's SAC on this task)
    was refused key by key. Each key is read as Brax's ``sac.train`` documents it, written out
    here apart from the code: the run's settings are the config's values; the keys with no
    meaning here are refused in one line, naming the key."""
    import functools
    from brax.training.agents.sac import networks as sac_networks
    from mujoco_playground.config import dm_control_suite_params
    from gnc_brax.config import ConfigError
    from gnc_brax.request import from_keywords
    given = dict(dm_control_suite_params.brax_sac_config("CartpoleBalance"))
    with pytest.raises(ConfigError, match="num_resets_per_eval 10 is Brax's PPO's"):
        from_keywords(TASK, given)
    resets = given.pop("num_resets_per_eval")
    assert resets == 10  # the key above is Playground's own, not one we made up
    config = from_keywords(TASK, given).config
    brax_meaning = {"num_envs": "num_envs", "batch_size": "batch_size",
                    "num_timesteps": "num_timesteps", "num_evals": "num_evals",
                    "grad_updates_per_step": "grad_updates_per_step",
                    "episode_length": "episode_length", "discounting": "gamma",
                    "learning_rate": ("lr_actor", "lr_critic"), "reward_scaling": "reward_scale",
                    "max_replay_size": "buffer_size", "min_replay_size": "learning_starts",
                    "normalize_observations": "normalize_obs"}
    hyper = from_keywords(TASK, given).hyper
    for key, ours in brax_meaning.items():
        for name in (ours if isinstance(ours, tuple) else (ours,)):
            got = getattr(config, name) if hasattr(config, name) else hyper[name]
            assert got == given[key], (key, name, got, given[key])
    assert config.layer_norm is True and given["network_factory"]["q_network_layer_norm"]
    assert given["action_repeat"] == 1  # accepted: one env step per action, as here
    # Playground's notebooks pass the factory as a partial of Brax's make_sac_networks
    partial = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(64,) * 4,
                                q_network_layer_norm=False)
    config = from_keywords(TASK, dict(network_factory=partial)).config
    assert (config.hidden_size, config.critic_layers, config.policy_layers,
            config.layer_norm) == (64, 4, 4, False)
    for bad, words in [(dict(action_repeat=2), "action_repeat 2: gnc_brax steps the env once"),
                       (dict(network_factory=sac_networks.make_sac_networks),
                        "a function that builds Brax's networks has no meaning here"),
                       (dict(network_factory={"hidden_layer_sizes": (64, 32)}),
                        "hidden_layer_sizes=.*one width"),
                       (dict(network_factory={"policy_network_layer_norm": True}),
                        "the policy has no LayerNorm"),
                       (dict(network_factory={"q_network_layer_norm": True}, layer_norm=False),
                        "network_factory and layer_norm both set layer_norm")]:
        with pytest.raises(ConfigError, match=words):
            from_keywords(TASK, bad)


def test_a_playground_object_is_recorded_as_data_that_rebuilds_it():
    """Issue 54: the recipe a run of a Playground object records (``env_build``) names the one
    DM Control task, with the config overrides it was loaded with, that matches the object in
    class, config and every other attribute; it is rebuilt from that data alone, and a recipe
    that is not such data (edited) is one line, nothing imported."""
    from mujoco_playground import registry
    from mujoco_playground._src.dm_control_suite import cartpole
    from envs import registry as ours
    from gnc_brax.api import env_of
    from gnc_brax.config import ConfigError
    short = registry.load("CartpoleBalance", config_overrides={"episode_length": 50})
    sparse = registry.load("CartpoleBalanceSparse")  # the same class and config: a method differs
    assert playground.recipe(short) == {"suite": "CartpoleBalance",
                                        "config_overrides": {"episode_length": 50}}
    assert playground.recipe(sparse) == {"suite": "CartpoleBalanceSparse", "config_overrides": {}}

    class Theirs(cartpole.Balance):  # a subclass of the user's: no task of the suite is it
        pass
    assert playground.recipe(Theirs(swing_up=False, sparse=False)) is None
    name, given = env_of(short)
    recipe = given.rebuild
    spec = ours.recorded_spec({"config": {"env": name}, "env_build": recipe})  # as a new process
    assert spec.episode_length == 50 and spec.own == {"episode_length": 50}
    assert playground.recipe(spec.make()._given) == recipe
    for bad, says in [({"suite": "os:system", "config_overrides": {}}, "not a DM Control task"),
                      ({"suite": "CartpoleBalance", "config_overrides": {"rm": 1}},
                       "not plain values of CartpoleBalance's config keys"),
                      ({"suite": "CartpoleBalance", "config_overrides": {"impl": "warp"}},
                       "not plain values")]:
        with pytest.raises(ConfigError, match=says):
            playground.rebuilt(bad)
