"""Each offline algorithm, run end to end through ``train.py --offline``'s main on a dataset of the
tiny env, beats the noisy behaviour policy that collected it; BC alone recovers that policy's
actions; GNC-BC's targets are hard copies; sweeps over β and seeds write their summary.

The behaviour policy is a noisy proportional controller ``a = clip(-K x + σ ε)``: its noise
costs it much of its return, while the noise-free controller is a good policy. Those two and
uniform random actions give the dataset's reference returns.
"""
import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from envs import make as make_env
from envs.wrappers import VecEnv
from gnc_brax.records import datasets, runlog
from gnc_brax.networks import make_networks
from gnc_brax.offline import cli
from gnc_brax.offline.collect import as_dataset, collect

# Its module fixtures (runs, compiled trainers) are made once per xdist worker: keep it on one.
pytestmark = pytest.mark.xdist_group("test_offline_algos")

K, NOISE = 1.0, 0.5
ENVS, STEPS = 64, 200  # 12,800 transitions
COMMON = ["--num_updates", "3000", "--eval_every", "1000", "--num_eval_envs", "32",
          "--hidden_size", "64", "--batch_size", "128", "--compile_cache", ""]
RUNS = {
    "gnc-bc": ["--sweep", "beta=0,0.05"],
    "td3-bc": ["--sweep", "alpha=0,2.5"],
    # IQL's default scale (1000 / return spread) suits 1000-step MuJoCo episodes; on 100-step
    # point_mass it makes rewards 35x larger and IQL unstable within these few updates.
    "iql": ["--reward_scale", "1"],
    "bcq": ["--vae_hidden_size", "64"],
}


def controller(params, obs, key):
    """params = (gain, noise std, uniform): the noisy controller, or uniform random actions."""
    gain, noise, uniform = params
    x = obs[:, :2]
    noisy = jnp.clip(-gain * x + noise * jax.random.normal(key, x.shape), -1.0, 1.0)
    return jnp.where(uniform > 0, jax.random.uniform(key, x.shape, minval=-1, maxval=1), noisy)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The behaviour dataset on disk, with the random and the noise-free controller's returns
    as its references."""
    venv = VecEnv(make_env("point_mass"), ENVS, 100)
    run = jax.jit(lambda params, key: collect(venv, controller, params, key, STEPS))
    returns = {}
    for name, params, seed in (("behaviour", (K, NOISE, 0.0), 0), ("random", (0., 0., 1.), 1),
                               ("expert", (K, 0.0, 0.0), 2)):
        rows, first = run(tuple(jnp.float32(p) for p in params), jax.random.PRNGKey(seed))
        returns[name] = float(np.nanmean(first))
        if name == "behaviour":
            behaviour = rows
    data = as_dataset(behaviour, None, dict(
        env="point_mass", kind="behaviour", policy=f"clip(-{K} x + {NOISE} N(0, 1))",
        policy_return=returns["behaviour"], ref_random_return=returns["random"],
        ref_expert_return=returns["expert"]))
    path = tmp_path_factory.mktemp("data") / "point_mass-noisy.hdf5"
    datasets.save(path, data)
    return path, returns


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory):
    """Each algorithm once (one compile each), shared by the tests below."""
    path, _ = tiny
    cache = {}

    def get(algo):
        if algo not in cache:
            out = tmp_path_factory.mktemp(algo)
            argv = ["--offline", str(path), "--algo", algo, "--out", str(out), "--overwrite"]
            assert cli.main(argv + COMMON + RUNS[algo]) == 0
            cache[algo] = out
        return cache[algo]

    return get


def final(run_dir):
    return runlog.read_metrics(run_dir)[-1]


@pytest.mark.parametrize("algo", list(RUNS))
def test_beats_the_behaviour_policy(algo, tiny, runs):
    _, ref = tiny
    out = runs(algo)
    run_dir = {"gnc-bc": out / "runs" / "beta=0.05_seed=0",
               "td3-bc": out / "runs" / "alpha=2.5_seed=0"}.get(algo, out)
    record = final(run_dir)
    assert ref["random"] < ref["behaviour"] < ref["expert"] - 10, ref
    # At least half of the way from the behaviour policy to the good one.
    assert record["eval_return"] > (ref["behaviour"] + ref["expert"]) / 2, (record, ref)
    assert record["updates"] == 3000
    assert record["normalized_score"] == pytest.approx(
        datasets.normalized_score(record["eval_return"], ref["random"], ref["expert"]), rel=1e-5)
    assert runlog.read_status(run_dir)["finished"]


def _policy_actions(run_dir, obs):
    saved = serialization.msgpack_restore((run_dir / runlog.PARAMS).read_bytes())
    nets = make_networks(4, 2, hidden_size=64, critic_layers=2, policy_layers=2)
    return np.asarray(nets.deterministic(saved["params"]["policy"],
                                         (obs - saved["obs_mean"]) / saved["obs_std"]))


def test_bc_alone_recovers_the_behaviour_actions(tiny, runs):
    """TD3+BC with α = 0 is behaviour cloning: its actions are the behaviour's mean action."""
    path, _ = tiny
    obs = datasets.load(path).observations[::25]
    noise = np.random.default_rng(0).normal(size=(2000, 1, 2))
    expected = np.clip(-K * obs[None, :, :2] + NOISE * noise, -1, 1).mean(0)
    learned = _policy_actions(runs("td3-bc") / "runs" / "alpha=0_seed=0", obs)
    error = np.abs(learned - expected)
    assert error.mean() < 0.05 and np.quantile(error, 0.9) < 0.1, (error.mean(), error.max())


def test_gnc_bc_targets_are_hard_copies():
    """App. G: ω' ← ω and θ' ← θ every 100 updates, and only then. Through the trainer's own
    update counter with GNC-BC's defaults (τ = 1, target_period = 100): between copies the
    targets stay exactly as they were while the online networks move; on updates 100 and 200
    they become the online networks exactly. Copying every update, or at another period or
    phase, fails."""
    from gnc_brax.config import algo_defaults, make_hyper
    from gnc_brax.offline_config import OfflineConfig
    from gnc_brax.offline_loop import OfflineData, make_offline_train
    from gnc_brax.types import Transition
    from gnc_brax.updates import adam_init
    rng = np.random.default_rng(0)
    n, f32 = 64, lambda x: jnp.asarray(x, jnp.float32)
    batch = Transition(obs=f32(rng.normal(size=(n, 4))), action=f32(rng.uniform(-1, 1, (n, 2))),
                       reward=f32(rng.normal(size=n)), next_obs=f32(rng.normal(size=(n, 4))),
                       terminated=jnp.zeros(n), truncated=jnp.zeros(n))
    data = OfflineData(batch, jnp.zeros(4), jnp.ones(4))
    static = set(OfflineConfig.__dataclass_fields__)
    config = OfflineConfig(**{k: v for k, v in algo_defaults("gnc-bc").items() if k in static},
                           algo="gnc-bc", env="point_mass", hidden_size=8, batch_size=16)
    trainer = make_offline_train(config, None, 4, 2)  # updates only: no env
    hyper = make_hyper("gnc-bc", {})
    # The trainer's state around networks drawn here (compiling flax's initializers would cost
    # seconds), the targets starting as copies as agent.init makes them.
    shapes = jax.eval_shape(trainer.agent.init, jax.random.PRNGKey(0), hyper)
    policy, critic = (jax.tree_util.tree_map(lambda x: f32(rng.normal(scale=0.5, size=x.shape)),
                                             shapes[name]) for name in ("policy", "critic"))
    nets = dict(policy=policy, target_policy=policy, critic=critic, target_critic=critic)
    state = jax.jit(lambda key, hyper, nets: trainer.init(key, hyper).replace(agent=dict(
        nets, policy_opt=adam_init(nets["policy"], hyper.lr_actor),
        critic_opt=adam_init(nets["critic"], hyper.lr_critic))))(
        jax.random.PRNGKey(0), hyper, nets)
    assert set(state.agent) == set(shapes)
    one_update = jax.jit(lambda s: trainer.updates(s, data, 1))
    leaves = lambda s, name: [np.asarray(x) for x in jax.tree_util.tree_leaves(s.agent[name])]
    same = lambda xs, ys: all(np.array_equal(x, y) for x, y in zip(xs, ys))
    for u in range(1, 201):
        before, state = state, one_update(state)
        assert int(state.updates) == u
        for online, target in (("critic", "target_critic"), ("policy", "target_policy")):
            now = leaves(state, target)
            copied, kept = same(now, leaves(state, online)), same(now, leaves(before, target))
            if u % 100 == 0:
                assert copied and not kept, f"update {u}: {target} is not a copy of {online}"
            else:
                assert kept and not copied, f"update {u}: {target} moved off the period 100"


def test_sweep_writes_runs_and_summary(runs):
    out = runs("gnc-bc")
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["beta"]) for r in rows] == [0.0, 0.05]
    assert all(int(r["seeds"]) == 1 for r in rows)
    config = runlog.read_config(out)
    assert config["sweep"]["runs"] == ["beta=0_seed=0", "beta=0.05_seed=0"]
    assert (out / "curves.png").exists() and (out / "normalized_score_vs_beta.png").exists()
    assert runlog.read_status(out)["finished"]
    run_config = runlog.read_config(out / "runs" / "beta=0_seed=0")
    assert run_config["hyper"]["beta"] == 0.0 and run_config["hyper"]["target_period"] == 100
    # The two runs differ only by β, so their curves differ.
    a, b = (runlog.read_metrics(out / "runs" / n) for n in config["sweep"]["runs"])
    assert [m["updates"] for m in a] == [1000, 2000, 3000]
    assert a[-1]["critic_loss"] != b[-1]["critic_loss"]


def test_single_run_folder(runs):
    out = runs("iql")
    config = runlog.read_config(out)
    assert config["config"]["algo"] == "iql" and config["offline"]
    assert config["hyper"] == {"expectile": 0.7, "gamma": 0.99, "lr_actor": 3e-4,
                               "lr_critic": 3e-4, "lr_value": 3e-4, "reward_scale": 1.0,
                               "target_period": 1, "tau": 0.005, "temperature": 3.0}
    assert config["dataset"]["transitions"] == ENVS * STEPS
    record = final(out)
    for key in ("eval_return", "eval_return_std", "normalized_score", "updates", "critic_loss",
                "actor_loss", "value_loss", "q_mean", "wall_s", "updates_per_s"):
        assert key in record, key
    assert (out / runlog.PARAMS).exists() and not (out / "runs").exists()


def test_iql_actor_learning_rate_follows_the_cosine_schedule():
    """IQL's reference decays the actor's learning rate by optax.cosine_decay_schedule."""
    import optax
    from gnc_brax import agents
    from gnc_brax.config import make_hyper
    from gnc_brax.offline_config import OfflineConfig
    from gnc_brax.types import Transition
    config = OfflineConfig(algo="iql", env="point_mass", num_updates=1000, hidden_size=8)
    agent = agents.family("iql").make("iql", config, 4, 2)
    hyper = make_hyper("iql", dict(lr_actor=3e-4, lr_critic=3e-4, lr_value=3e-4, tau=0.005,
                                   target_period=1, gamma=0.99, expectile=0.7, temperature=3.0,
                                   reward_scale=1.0))
    params = agent.init(jax.random.PRNGKey(0), hyper)
    batch = Transition(obs=jnp.ones((8, 4)), action=jnp.zeros((8, 2)), reward=jnp.ones(8),
                       next_obs=jnp.ones((8, 4)), terminated=jnp.zeros(8), truncated=jnp.zeros(8))
    update = jax.jit(agent.update)
    schedule = optax.cosine_decay_schedule(3e-4, 1000)
    for step in (0, 250, 500, 1000):
        out, _, _ = update(params, hyper, batch, jax.random.PRNGKey(1), step)
        np.testing.assert_allclose(out["policy_opt"].hyperparams["learning_rate"],
                                   schedule(step), rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(out["critic_opt"].hyperparams["learning_rate"], 3e-4)
