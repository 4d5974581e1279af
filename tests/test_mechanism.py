"""The mechanism metrics (``gnc_brax/mechanism.py``) against independent references: NumPy
rollouts of small envs whose dynamics are written out again here, Drift's closed-form Q, the
Appendix E networks as matrix products (``tests/test_agents_reference.py``'s helpers) and
central differences in float64. Nothing here calls the function it checks to make the answer.

Planted bugs each of these catches (TESTING.md lists them): the termination mask dropped from
the return, the entropy bonus of the first action kept, the discount's recursion applied
before the scored states are added, max for min over the critics, the 95th percentile for the
mean, the raw observation for the normalized one in the Lipschitz estimate.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from gnc_brax import mechanism
from gnc_brax.acting import evaluate
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax import agents
from tests.test_agents_reference import (ACT, ALPHA, HIDDEN, OBS, _batch, _np, _params, _q,
                                         _squashed_sample, _transition)
from tests.test_drift_theory import drift_q


def _agent(algo, num_critics):
    """test_agents_reference's agent, measuring (the update's metrics need the flag)."""
    config = TrainConfig(env="point_mass", algo=algo, hidden_size=HIDDEN, critic_layers=3,
                         policy_layers=2, num_critics=num_critics, action_cube=True,
                         mechanism_metrics=True)
    return agents.family(algo).make(algo, config, OBS, ACT)


class Cliff(Env):
    """x' = x + 0.2 clip(a), reward 1 - |x'|, terminated once |x'| > 1.2 (a termination
    within the episodes of the policies below); obs [x, 1]."""
    observation_size, action_size, backend = 2, 1, "none"

    def reset(self, rng):
        x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        return State(x, jnp.concatenate([x, jnp.ones(1)]), jnp.zeros(()), jnp.zeros(()), {}, {})

    def step(self, state, action):
        x = state.pipeline_state + 0.2 * jnp.clip(action, -1.0, 1.0)
        return state.replace(pipeline_state=x, obs=jnp.concatenate([x, jnp.ones(1)]),
                             reward=1.0 - jnp.abs(x[0]), done=(jnp.abs(x[0]) > 1.2) * 1.0)


def cliff_action(x):  # pushes x < 0.1 away from 0 (terminating), x ≥ 0.1 towards it
    return np.where(x < 0.1, -0.7, -np.clip(x / 0.2, -1, 1))


def cliff_log_prob(x):  # any function of the state: the return's bonus takes what it is given
    return -0.5 - 0.3 * x


def critic_of(x, a):
    return 3.0 * x + a ** 2 + 10.0


def reference_bias(x0, gamma, alpha, scale, episode_length, terminate=True):
    """Per env: mean over the scored states of Q - G, and of G, by a backward sum over each
    rollout (not the module's forward accumulation)."""
    horizon = max(1, math.ceil(math.log(mechanism.TAIL) / math.log(gamma)))
    window = max(1, episode_length - horizon)
    biases, returns = [], []
    for x in x0:
        rewards, bonus, q = [], [], []
        for t in range(window + horizon):
            a = float(cliff_action(x))
            q.append(critic_of(x, a))
            bonus.append(alpha * cliff_log_prob(x))
            x = x + 0.2 * np.clip(a, -1, 1)
            rewards.append(scale * (1 - abs(x)))
            if terminate and abs(x) > 1.2:
                break
        n = len(rewards)
        g = np.zeros(n + 1)
        for t in reversed(range(n)):  # G_t = c r_t + γ (G_{t+1} - α log π_{t+1})
            nxt = g[t + 1] - (bonus[t + 1] if t + 1 < n else 0.0)
            g[t] = rewards[t] + gamma * nxt
        scored = range(min(window, n))
        biases.append(np.mean([q[t] - g[t] for t in scored]))
        returns.append(np.mean([g[t] for t in scored]))
    return np.array(biases), np.array(returns)


def run_value_episodes(env, num_envs, episode_length, gamma, alpha, scale, seed=3):
    def policy(obs, key):
        x = obs[:, 0]
        return (jnp.where(x < 0.1, -0.7, -jnp.clip(x / 0.2, -1, 1))[:, None], -0.5 - 0.3 * x)

    critic = lambda obs, a: 3.0 * obs[:, 0] + a[:, 0] ** 2 + 10.0
    key = jax.random.PRNGKey(seed)
    out = jax.jit(lambda k: mechanism.value_episodes(env, policy, critic, k, num_envs,
                                                     episode_length, gamma, alpha, scale))(key)
    # The start states the function drew: the same split of its key, reset in NumPy's terms.
    k_reset = jax.random.split(key)[0]
    x0 = np.asarray(jax.vmap(env.reset)(jax.random.split(k_reset, num_envs)).pipeline_state,
                    np.float64)[:, 0]
    return {k: float(v) for k, v in out.items()}, x0


@pytest.mark.parametrize("gamma, alpha, scale, episode_length", [
    (0.9, 0.25, 2.0, 60),   # T > H: the first T - H states scored, the rollout as long as T
    (0.75, 0.0, 1.0, 5),    # T < H: the start states alone, the rollout past the time limit
    (0.95, 0.5, 1.0, 200)])
def test_overestimation_matches_a_numpy_rollout(gamma, alpha, scale, episode_length):
    got, x0 = run_value_episodes(Cliff(), 8, episode_length, np.float32(gamma),
                                 np.float32(alpha), np.float32(scale))
    biases, returns = reference_bias(x0, float(np.float32(gamma)), alpha, scale, episode_length)
    assert any(x < 0.1 for x in x0) and any(x >= 0.1 for x in x0)  # both kinds of episode
    np.testing.assert_allclose(got["overestimation"], np.mean(biases), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(got["overestimation_std"], np.std(biases), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(got["value_return"], np.mean(returns), rtol=1e-4, atol=1e-3)
    # The check sees a dropped termination mask: that reference is far off.
    unmasked, _ = reference_bias(x0, float(np.float32(gamma)), alpha, scale, episode_length,
                                 terminate=False)
    assert abs(np.mean(unmasked) - np.mean(biases)) > 0.05, (unmasked, biases)


def test_an_exact_critic_of_drift_scores_zero():
    """Drift's optimal Q in closed form (tests/test_drift_theory.py) as the critic of the optimal
    policy: the overestimation is 0 within the cut tail's bound γ^H max|V| ≤ TAIL/(1-γ); the
    same critic raised by 5 scores 5."""
    from envs.tiny import Drift
    gamma = 0.99
    policy = lambda obs, key: (-jnp.clip(obs[:, :1] / 0.2, -1, 1), jnp.zeros(obs.shape[0]))
    for shift in (0.0, 5.0):
        critic = lambda obs, a: drift_q(obs[:, 0], a[:, 0]) + shift
        out = jax.jit(lambda k: mechanism.value_episodes(
            Drift(), policy, critic, k, 16, 50, gamma, 0.0, 1.0))(jax.random.PRNGKey(0))
        bound = mechanism.TAIL / (1 - gamma)
        assert abs(float(out["overestimation"]) - shift) <= bound, out
        assert float(out["value_return"]) > 80  # the optimal return from a start in [-1, 1]


def test_action_gradients_match_central_differences():
    """‖∇_a Q‖ (mean, 95th percentile) and Σ_i ∂Q/∂a_i at given actions, of the Appendix E
    critic written as matrix products, differenced in float64."""
    nets = _agent("gnc", 2).extra["networks"]
    critic, _, _, _ = _params(nets, 4)
    rng = np.random.default_rng(11)
    obs, action = rng.normal(size=(64, OBS)), rng.uniform(-0.9, 0.9, size=(64, ACT))
    q_fn = lambda o, a: jnp.min(nets.critic_apply(critic, o, a), axis=0)
    got = jax.jit(lambda o, a: mechanism.action_gradients(q_fn, o, a))(
        jnp.asarray(obs, jnp.float32), jnp.asarray(action, jnp.float32))
    c, h = _np(critic), 1e-6
    grad = np.stack([(np.min(_q(c, obs, action + h * e), 0) - np.min(_q(c, obs, action - h * e),
                                                                     0)) / (2 * h)
                     for e in np.eye(ACT)], axis=-1)
    norm = np.linalg.norm(grad, axis=-1)
    np.testing.assert_allclose(float(got["grad_a_q_policy"]), norm.mean(), rtol=1e-4)
    np.testing.assert_allclose(float(got["grad_a_q_policy_p95"]), np.percentile(norm, 95),
                               rtol=1e-4)
    np.testing.assert_allclose(float(got["grad_a_q_sum"]), grad.sum(-1).mean(), rtol=1e-4,
                               atol=1e-5)
    assert abs(norm.mean() - np.percentile(norm, 95)) > 0.05 * norm.mean()  # tells them apart


def test_lipschitz_is_the_jacobians_spectral_norm():
    """π(s) = tanh(W s + b): its Jacobian diag(1 - tanh²) W, NumPy's 2-norm of it."""
    rng = np.random.default_rng(5)
    w, b = rng.normal(size=(3, 5)), rng.normal(size=3)
    obs = rng.normal(size=(7, 5))
    policy = lambda o: jnp.tanh(o @ jnp.asarray(w.T, jnp.float32) + jnp.asarray(b, jnp.float32))
    got = np.asarray(jax.jit(mechanism.policy_lipschitz(policy))(jnp.asarray(obs, jnp.float32)))
    want = [np.linalg.norm((1 - np.tanh(w @ s + b) ** 2)[:, None] * w, 2) for s in obs]
    np.testing.assert_allclose(got, want, rtol=1e-4)
    frobenius = [np.linalg.norm((1 - np.tanh(w @ s + b) ** 2)[:, None] * w) for s in obs]
    assert np.max(np.abs(np.array(frobenius) - want)) > 0.1  # not the Frobenius norm


def test_smoothness_on_a_fixed_episode():
    """The evaluation's mean ‖a_t - a_{t-1}‖ and mean Lipschitz over its alive states, against
    the same episodes stepped in NumPy (terminations included)."""
    env, n, length = Cliff(), 6, 30
    policy = lambda o: jnp.where(o[:, :1] < 0.1, -0.7, -jnp.clip(o[:, :1] / 0.2, -1, 1))
    lipschitz = lambda o: 1.0 + o[:, 0] ** 2  # a stand-in: the mean over alive states is checked
    key = jax.random.PRNGKey(2)
    _, lengths, smooth = jax.jit(lambda k: evaluate(env, policy, k, n, length,
                                                    lipschitz=lipschitz))(key)
    x0 = np.asarray(jax.vmap(env.reset)(jax.random.split(key, n)).pipeline_state)[:, 0]
    changes, lips, steps = [], [], 0
    for x in x0.astype(np.float64):
        prev = None
        for t in range(length):
            a = float(cliff_action(x))
            lips.append(1.0 + x ** 2)
            if prev is not None:
                changes.append(abs(a - prev))
            prev, x = a, x + 0.2 * np.clip(a, -1, 1)
            steps += 1
            if abs(x) > 1.2:
                break
    assert int(np.sum(lengths)) == steps and steps < n * length  # some episodes terminated
    np.testing.assert_allclose(float(smooth["action_change"]), np.mean(changes), rtol=1e-4)
    np.testing.assert_allclose(float(smooth["policy_lipschitz"]), np.mean(lips), rtol=1e-4)
    np.testing.assert_allclose(float(smooth["policy_lipschitz_max"]), np.max(lips), rtol=1e-4)


def test_gnc_terms_and_gradient_norms_of_an_update():
    """One gnc update's reported sizes: the value penalty β mean ‖∇_a' Q'_i(s', a')‖ over the
    target critics at the sampled next actions against mean |Q'_i|, the regularizer's |β/√|A|
    Σ_j ∂Q/∂a_j| of the lowest critic against its |Q|, by central differences; and the loss
    gradients' global norms, against NumPy's norm of the losses' gradients."""
    beta = 0.5
    agent = _agent("gnc", 2)
    nets = agent.extra["networks"]
    critic, target_critic, policy, _ = _params(nets, 6)
    hyper = make_hyper("gnc", {"beta": beta, "alpha": ALPHA})
    batch = _batch()
    state = dict(agent.init(jax.random.PRNGKey(0), hyper), critic=critic,
                 target_critic=target_critic, policy=policy)
    key = jax.random.PRNGKey(8)
    _, metrics, (_, grads) = jax.jit(agent.update)(state, hyper, _transition(batch), key, 0)
    k_critic, k_actor = jax.random.split(key)
    h = 1e-6

    def slope(params, obs, action, direction):
        return (_q(params, obs, action + h * direction) - _q(params, obs, action - h * direction)
                ) / (2 * h)

    # The critic's target: next actions from k_critic (the update's own split).
    eps = np.asarray(jax.random.normal(k_critic, (4, ACT)), np.float64)
    next_action, _ = _squashed_sample(_np(policy), batch["next_obs"], eps)
    t = _np(target_critic)
    grad = np.stack([slope(t, batch["next_obs"], next_action, e) for e in np.eye(ACT)], -1)
    np.testing.assert_allclose(float(metrics["critic_gnc_term"]),
                               beta * np.mean(np.linalg.norm(grad, axis=-1)), rtol=1e-4)
    np.testing.assert_allclose(float(metrics["critic_q_term"]),
                               np.mean(np.abs(_q(t, batch["next_obs"], next_action))), rtol=1e-4)
    # The actor's: actions from k_actor, the lowest critic per sample.
    eps = np.asarray(jax.random.normal(k_actor, (4, ACT)), np.float64)
    action, _ = _squashed_sample(_np(policy), batch["obs"], eps)
    c = _np(critic)
    q = _q(c, batch["obs"], action)
    lowest = np.argmin(q, axis=0)
    total = slope(c, batch["obs"], action, np.ones(ACT))[lowest, np.arange(4)]
    np.testing.assert_allclose(float(metrics["actor_gnc_term"]),
                               np.mean(np.abs(beta / np.sqrt(ACT) * total)), rtol=1e-4)
    np.testing.assert_allclose(float(metrics["actor_q_term"]),
                               np.mean(np.abs(q[lowest, np.arange(4)])), rtol=1e-4)
    assert np.mean(np.abs(q[1 - lowest, np.arange(4)])) != pytest.approx(
        float(metrics["actor_q_term"]), rel=1e-3)  # the other critic's would differ
    for name in ("critic", "actor"):
        leaves = [np.asarray(x, np.float64).ravel() for x in jax.tree_util.tree_leaves(
            grads[name])]
        np.testing.assert_allclose(float(metrics[f"{name}_grad_norm"]),
                                   np.linalg.norm(np.concatenate(leaves)), rtol=1e-5)


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_every_online_agent_reports_them(algo, tmp_path):
    """A tiny run's records carry every mechanism metric for SAC, TD3 and DDPG alike, finite,
    and none of GNC's term sizes where the algorithm has no GNC term; off (ddpg's second run),
    none at all."""
    import json
    import train
    from tests.test_golden import ONLINE
    names = ("overestimation", "overestimation_std", "value_return", "grad_a_q_policy",
             "grad_a_q_policy_p95", "grad_a_q_sum", "action_change", "policy_lipschitz",
             "policy_lipschitz_max", "reward_abs", "critic_grad_norm", "actor_grad_norm")
    for on in ("true", "false") if algo == "ddpg" else ("true",):
        out = tmp_path / f"{algo}-{on}"
        assert train.main(ONLINE + ["--algo", algo, "--out", str(out),
                                    "--mechanism_metrics", on]) == 0
        last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
        if on == "true":
            assert all(np.isfinite(last[k]) for k in names), last
        else:
            assert not any(k in last for k in names), last
        assert "critic_gnc_term" not in last and "actor_gnc_term" not in last


@pytest.mark.parametrize("algo", ["sac", "gnc", "td3", "ddpg"])
def test_what_the_metrics_read_of_each_agent(algo):
    """``Agent.critics``: the estimate is min_i Q_i (what the targets take); the actor's critic
    the lowest per sample (SAC, GNC) or the first (TD3, DDPG: Fujimoto et al.'s Q_θ1); the
    critics' policy the sampled one with its log-density (soft) or the tanh mean with none;
    the temperature the fixed α, or 0."""
    num_critics = 1 if algo == "ddpg" else 2
    agent = _agent(algo, num_critics)
    nets = agent.extra["networks"]
    critic, _, policy, _ = _params(nets, 12)
    if num_critics == 2:  # the first critic the larger: neither the min nor the mean
        critic["params"]["Dense_3"]["bias"] = critic["params"]["Dense_3"]["bias"].at[0].add(3.0)
    state = dict(critic=critic, policy=policy)
    hyper = make_hyper(algo, {"alpha": ALPHA} if algo in ("sac", "gnc") else {})
    batch = _batch()
    obs, action = (jnp.asarray(batch[k], jnp.float32) for k in ("obs", "action"))
    q = _q(_np(critic), batch["obs"], batch["action"])
    parts = agent.critics
    np.testing.assert_allclose(np.asarray(parts.value(state, obs, action)), q.min(0), rtol=1e-5)
    actor = q.min(0) if algo in ("sac", "gnc") else q[0]
    np.testing.assert_allclose(np.asarray(parts.actor_q(state, obs, action)), actor, rtol=1e-5)
    if num_critics == 2:
        assert np.max(np.abs(q[0] - q.min(0))) > 0.05
    key = jax.random.PRNGKey(4)
    got_action, got_log_prob = parts.policy(state, hyper, obs, key)
    if algo in ("sac", "gnc"):
        eps = np.asarray(jax.random.normal(key, (4, ACT)), np.float64)
        want_action, want_log_prob = _squashed_sample(_np(policy), batch["obs"], eps)
        np.testing.assert_allclose(float(parts.alpha(state, hyper)), ALPHA)
    else:
        from tests.test_agents_reference import _mean_action
        want_action, want_log_prob = _mean_action(_np(policy), batch["obs"]), np.zeros(4)
        assert float(parts.alpha(state, hyper)) == 0.0
    np.testing.assert_allclose(np.asarray(got_action), want_action, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(got_log_prob), want_log_prob, rtol=1e-4, atol=1e-5)


def test_measuring_compiles_once_and_repeats_bit_for_bit():
    """With the metrics on, three epochs trace the epoch and the evaluation once (the value
    episodes' and the smoothness' carries keep their structure), and the same seed gives the
    same metrics bit for bit."""
    from gnc_brax.loop import make_train
    config = TrainConfig(env="point_mass_edge", algo="gnc", num_envs=4, num_timesteps=16 + 3 * 40,
                         num_evals=3, batch_size=16, grad_updates_per_step=2, learning_starts=16,
                         hidden_size=16, critic_layers=1, policy_layers=1, num_eval_envs=2,
                         episode_length=10, buffer_size=64, mechanism_metrics=True)
    trainer = make_train(config)
    epoch = jax.jit(trainer.epoch)

    def run():
        key = jax.random.PRNGKey(0)
        state = trainer.prefill(trainer.init(key, make_hyper("gnc", {})))
        records = []
        for _ in range(3):
            state, metrics = epoch(state)
            records.append(jax.device_get(metrics))
        return records

    first, second = run(), run()
    assert trainer.trace_counts["epoch"] == 1 and trainer.trace_counts["evaluate"] == 1
    assert epoch._cache_size() == 1
    for a, b in zip(first, second):
        for k in ("overestimation", "policy_lipschitz", "grad_a_q_policy", "critic_gnc_term"):
            assert np.array_equal(a[k], b[k]), k
    assert np.isfinite(first[-1]["overestimation"])
