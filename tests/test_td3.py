"""TD3 and DDPG: target smoothing, delayed updates, and learning the tiny env."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import agents
from gnc_brax.agents.td3 import smoothed_target_action
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax.loop import make_train
from gnc_brax.types import Transition

# Its module fixtures (runs, compiled trainers) are made once per xdist worker: keep it on one.
pytestmark = pytest.mark.xdist_group("test_td3")

TINY = dict(env="point_mass", num_envs=16, batch_size=128, grad_updates_per_step=8,
            hidden_size=64, num_eval_envs=32, buffer_size=20000, learning_starts=400,
            normalize_obs=False)


def test_target_smoothing_noise_is_clipped():
    action = jnp.zeros((20000, 3))
    key = jax.random.PRNGKey(0)
    smoothed = smoothed_target_action(action, key, 0.2, 0.5)
    assert float(jnp.max(jnp.abs(smoothed))) <= 0.5 + 1e-7
    np.testing.assert_allclose(float(jnp.std(smoothed)), 0.2, rtol=0.05)
    tight = smoothed_target_action(action, key, 0.2, 0.05)
    assert float(jnp.max(jnp.abs(tight))) <= 0.05 + 1e-7
    near_edge = smoothed_target_action(jnp.full((1000, 3), 0.9), key, 0.2, 0.5)
    assert float(jnp.max(near_edge)) <= 1.0  # still inside the action bounds
    np.testing.assert_array_equal(smoothed_target_action(action, key, 0.2, 0.0), action)


def test_td3_target_uses_the_smoothed_target_action_and_min_of_critics():
    config = TrainConfig(env="point_mass", algo="td3", hidden_size=16, num_critics=2,
                         action_cube=True)
    agent = agents.family("td3").make("td3", config, 4, 2)
    nets, critic_loss = agent.extra["networks"], agent.extra["critic_loss"]
    critic_init, policy_init = jax.jit(nets.critic_init), jax.jit(nets.policy_init)
    critic = critic_init(jax.random.PRNGKey(0))
    target_critic = critic_init(jax.random.PRNGKey(1))
    target_policy = policy_init(jax.random.PRNGKey(2))
    hyper = make_hyper("td3", {"gamma": 0.9, "target_noise": 0.3, "target_noise_clip": 0.4})
    obs = jax.random.normal(jax.random.PRNGKey(3), (5, 4))
    next_obs = jax.random.normal(jax.random.PRNGKey(4), (5, 4))
    batch = Transition(obs=obs, action=jnp.zeros((5, 2)), reward=jnp.arange(5.0),
                       next_obs=next_obs, terminated=jnp.array([0, 1, 0, 0, 0.0]),
                       truncated=jnp.zeros(5))
    key = jax.random.PRNGKey(5)
    next_action = smoothed_target_action(nets.deterministic(target_policy, next_obs), key, 0.3,
                                         0.4)
    q_next = jnp.min(nets.critic_apply(target_critic, next_obs, next_action), axis=0)
    target = batch.reward + 0.9 * (1 - batch.terminated) * q_next
    q = nets.critic_apply(critic, obs, batch.action)
    expected = 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0))
    got = jax.jit(critic_loss)(critic, target_critic, target_policy, hyper, batch, key)
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def _same(a, b):
    return all(bool(jnp.all(x == y)) for x, y in
               zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.fixture(scope="module")
def td3():
    trainer = make_train(TrainConfig(**TINY, algo="td3", policy_delay=2, num_timesteps=3000,
                                     num_evals=1))
    state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0),
                                                           make_hyper("td3", {"tau_actor": 0.5})))
    return trainer, state, jax.jit(trainer.sgd_step)


def test_td3_actor_ascends_the_updated_critic(td3):
    """TD3's reference code updates the critic, then the actor on the updated critic."""
    from gnc_brax import replay
    trainer, state, step = td3
    s1, _ = step(state, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    s2, _ = step(s1, key)  # an actor update
    # sgd_step's batch (its key's first half; observations unnormalized in TINY).
    batch = replay.sample(s1.replay, jax.random.split(key)[0], TINY["batch_size"])
    actor_loss = trainer.agent.extra["actor_loss"]

    def actor_grads(critic):
        return jax.grad(lambda p: actor_loss(p, critic, batch.obs))(s1.agent["policy"])

    # The actor's first Adam step: its first moment is (1 - b1) times the gradient it used.
    mu = s2.agent["policy_opt"].inner_state[0].mu
    leaves = lambda tree: jax.tree_util.tree_leaves(tree)
    for got, want in zip(leaves(mu), leaves(actor_grads(s2.agent["critic"]))):
        np.testing.assert_allclose(got, 0.1 * want, rtol=1e-4, atol=1e-8)
    stale = leaves(actor_grads(s1.agent["critic"]))
    assert not all(np.allclose(g, 0.1 * w, rtol=1e-4, atol=1e-8) for g, w in zip(leaves(mu), stale))


def test_td3_delays_the_actor_and_the_targets(td3):
    _, state, step = td3
    s1, _ = step(state, jax.random.PRNGKey(1))  # update 1: critic only
    a0, a1 = state.agent, s1.agent
    assert not _same(a1["critic"], a0["critic"])
    assert _same(a1["policy"], a0["policy"])
    assert _same(a1["policy_opt"], a0["policy_opt"])
    assert _same(a1["target_policy"], a0["target_policy"])
    assert _same(a1["target_critic"], a0["target_critic"])
    s2, _ = step(s1, jax.random.PRNGKey(2))  # update 2: actor and targets too
    a2 = s2.agent
    assert not _same(a2["policy"], a1["policy"])
    assert not _same(a2["target_policy"], a1["target_policy"])
    assert not _same(a2["target_critic"], a1["target_critic"])
    # the target actor moved half way (tau_actor = 0.5) towards the new actor
    for t_new, t_old, p in zip(jax.tree_util.tree_leaves(a2["target_policy"]),
                               jax.tree_util.tree_leaves(a1["target_policy"]),
                               jax.tree_util.tree_leaves(a2["policy"])):
        np.testing.assert_allclose(t_new, t_old + 0.5 * (p - t_old), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_learns_the_tiny_env(algo):
    """Both learn point_mass: the final evaluation far above a random policy's return.

    Random actions score about 21 here (18 to 21 over evaluation keys; tests/test_loop.py
    measures it), holding still 22, the best is 100. The test's settings are not Table 1's:
    2000 random-action transitions first and learning rates of 1e-3. With TD3's usual 400 and
    3e-4, the tanh of the deterministic actor saturates within the first epoch on some seeds
    (pre-tanh means of 10 to 17), into a bang-bang policy that overshoots out of the disc, and
    stays there: 2 seeds of 10 ended near 5 for each algorithm. With these settings, on CPU
    (XLA's fusion emitters off, as conftest.py sets), the final evaluations of seeds 0 to 9
    were 84.0 to 90.4 for td3 (seed 0: 89.9) and 75.2 to 90.6 for ddpg (seed 0: 86.6, DDPG's
    exploration noise 0.3); the bar of 60 is about 3x random and 15 below the worst seed.

    What this test cannot see, measured by planting each bug and rerunning seeds 0 to 4:
    a critic target that bootstraps through terminations (no ``1 - terminated``) learns as
    well or better here (final td3 85.5 to 90.3, ddpg 86.4 to 89.9): under 2% of the replay's
    transitions are terminal, and a learned actor stays in the disc, where bootstrapping past
    its edge changes no choice it makes. It fails
    ``test_td3_target_uses_the_smoothed_target_action_and_min_of_critics`` above (td3) and
    tests/test_agents_reference.py's ``test_deterministic_critic_target`` (td3, ddpg);
    which critic the actor ascends (TD3's first), that file's
    ``test_deterministic_actor_ascends_the_first_critic``.
    """
    trainer = make_train(TrainConfig(**{**TINY, "learning_starts": 2000}, algo=algo,
                                     num_timesteps=20000, num_evals=5,
                                     num_critics=1 if algo == "ddpg" else 2))
    # DDPG explores only through its action noise: it needs more of it on this task.
    hyper = make_hyper(algo, {"expl_noise": 0.3 if algo == "ddpg" else 0.2,
                              "tau_actor": 0.005, "lr_actor": 1e-3, "lr_critic": 1e-3})
    state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0), hyper))
    epoch = jax.jit(trainer.epoch)
    returns = []
    for _ in range(5):
        state, m = epoch(state)
        returns.append(float(m["eval_return"]))
    assert returns[-1] > 60, returns
