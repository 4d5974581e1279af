"""Time-limit truncation bootstraps from the true final observation; termination does not."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tiny import PointMass
from envs.wrappers import VecEnv
from gnc_brax import agents
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax.types import Transition


@pytest.mark.parametrize("algo", ["sac", "gnc"])
def test_critic_target_on_hand_made_transitions(algo):
    config = TrainConfig(env="point_mass", algo=algo, hidden_size=16, num_critics=2,
                         action_cube=True, policy="paper")
    agent = agents.family(algo).make(algo, config, 4, 2)
    nets, critic_loss = agent.extra["networks"], agent.extra["critic_loss"]
    critic = nets.critic_init(jax.random.PRNGKey(0))
    target_critic = nets.critic_init(jax.random.PRNGKey(1))
    policy = nets.policy_init(jax.random.PRNGKey(2))
    hyper = make_hyper(algo, {"beta": 0.3, "gamma": 0.9} if algo == "gnc" else {"gamma": 0.9})
    alpha = 0.1
    obs = jnp.array([[0.1, 0.2, 0.0, 0.0]] * 3)
    next_obs = jnp.array([[0.5, -0.5, 1.0, 0.0], [0.3, 0.3, 0.0, 1.0], [-0.2, 0.1, 0.5, 0.5]])
    batch = Transition(obs=obs, action=jnp.zeros((3, 2)), reward=jnp.array([1.0, 2.0, 3.0]),
                       next_obs=next_obs,
                       terminated=jnp.array([1.0, 0.0, 0.0]),  # a termination
                       truncated=jnp.array([0.0, 1.0, 0.0]))  # a truncation, then a plain step
    key = jax.random.PRNGKey(3)

    # The target written out by hand from the networks.
    next_action, next_log_prob = nets.sample(policy, next_obs, key)
    q_next = nets.critic_apply(target_critic, next_obs, next_action)  # [2, 3]
    if algo == "gnc":
        grads = jax.vmap(lambda p: jax.grad(lambda a: jnp.sum(nets.critic_apply_one(p, next_obs, a)))
                         (next_action))(target_critic)
        q_next = q_next - 0.3 * jnp.linalg.norm(grads, axis=-1)
    v_next = jnp.min(q_next, axis=0) - alpha * next_log_prob
    expected_target = jnp.array([1.0, 2.0 + 0.9 * v_next[1], 3.0 + 0.9 * v_next[2]])
    q = nets.critic_apply(critic, obs, batch.action)
    expected = 0.5 * jnp.mean(jnp.sum((q - expected_target) ** 2, axis=0))
    got = critic_loss(critic, target_critic, policy, alpha, hyper, batch, key)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # And the termination really ignores the next state: changing it changes nothing there.
    moved = batch.replace(next_obs=batch.next_obs.at[0].set(9.0))
    got_moved = critic_loss(critic, target_critic, policy, alpha, hyper, moved, key)
    np.testing.assert_allclose(got_moved, expected, rtol=1e-5)


def test_vec_env_keeps_the_true_final_observation():
    env = PointMass(start_radius=(0.1, 0.2), pipeline="mjx")  # MJX's own state through the wrapper
    venv = VecEnv(env, num_envs=2, episode_length=5)
    state = jax.jit(venv.reset)(jax.random.PRNGKey(0))
    first_obs = np.asarray(state.starts.obs[:, 0])  # each env's start slot for its next episode
    step = jax.jit(venv.step)
    action = jnp.array([[0.5, 0.0], [0.0, 0.0]])
    for t in range(5):
        before = np.asarray(state.core.obs)
        state, tr, done, ep_ret = step(state, action)
        np.testing.assert_array_equal(tr.obs, before)
        if t < 4:
            assert not np.any(np.asarray(done))
            np.testing.assert_array_equal(tr.next_obs, state.core.obs)
    # The time limit: truncated, not terminated; next_obs is where the env got to, the state
    # restarted from its first start slot.
    np.testing.assert_array_equal(tr.truncated, [1.0, 1.0])
    np.testing.assert_array_equal(tr.terminated, [0.0, 0.0])
    assert not np.allclose(tr.next_obs[0], first_obs[0])
    np.testing.assert_array_equal(state.core.obs, first_obs)
    np.testing.assert_array_equal(state.steps, [0, 0])


def test_vec_env_flags_a_termination():
    env = PointMass(bound=0.3, start_radius=(0.01, 0.02))
    venv = VecEnv(env, num_envs=1, episode_length=1000)
    state = jax.jit(venv.reset)(jax.random.PRNGKey(0))
    step = jax.jit(venv.step)
    for _ in range(200):
        state, tr, done, _ = step(state, jnp.array([[1.0, 1.0]]))
        if bool(done[0]):
            break
    assert bool(done[0])
    np.testing.assert_array_equal(tr.terminated, [1.0])
    np.testing.assert_array_equal(tr.truncated, [0.0])
    assert float(jnp.linalg.norm(tr.next_obs[0, :2])) > 0.3  # the real final position
