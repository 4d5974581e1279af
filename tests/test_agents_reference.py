"""The critic targets and actor objectives of every online agent against a reference written
from the papers, on hand-made batches: the bugs a learning test on the tiny env cannot see.

Issue 26's audit planted three bugs that the learning tests (``tests/test_loop.py``,
``tests/test_td3.py``) pass with: +β for -β in eq. (12), the max of the twin critics for the
min in the actor's objective, and no terminal mask in the critic target. This file and
``tests/test_gnc.py`` / ``tests/test_targets.py`` are where they fail:

* eq. (12)'s sign: ``test_gnc.py::test_value_penalty_matches_finite_differences``,
  ``test_gnc.py::test_losses_and_policy_gradient_match_the_paper_from_scratch``,
  ``test_targets.py::test_critic_target_on_hand_made_transitions[gnc]``;
* SAC/GNC's min of the twin critics in the actor: ``test_gnc.py``'s from-scratch test (gnc)
  and ``test_sac_family_actor_takes_the_min_of_the_critics`` here (sac, gnc-vp, gnc);
* the terminal mask: ``test_targets.py`` and ``test_gnc.py`` (sac, gnc), and
  ``test_deterministic_critic_target`` here (td3 and ddpg; ``test_td3.py``'s target test sees
  td3's alone).

The reference is plain NumPy in float64 on the parameter arrays (the MLPs of Appendix E as
matrix products, the tanh-Gaussian by hand), never our networks' or losses' functions. The
only thing it takes from our code is the noise a key draws (``jax.random.normal(key, shape)``),
as tests/test_gnc.py does. Each test also checks that the planted bug's reference differs from
the right one by a wide margin on its batch, so that the comparison can see the bug.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import agents
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax.types import Transition

OBS, ACT, HIDDEN = 4, 2, 16
# Exact in float32, as make_hyper stores them.
GAMMA, REWARD_SCALE, ALPHA = 0.75, 2.0, 0.25
TARGET_NOISE, TARGET_NOISE_CLIP = 0.25, 0.375


# --- the reference ----------------------------------------------------------------------------

def _np(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def _mlp(p, x, layers):
    """Dense -> ReLU, ``layers`` times, then a Dense: x [B, in] -> [B, out]."""
    for i in range(layers):
        x = np.maximum(x @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"], 0.0)
    return x @ p[f"Dense_{layers}"]["kernel"] + p[f"Dense_{layers}"]["bias"]


def _q(critics, obs, action):
    """Every critic on [s, a, a³] (Appendix E's input): [num_critics, B]."""
    x = np.concatenate([obs, action, action ** 3], axis=-1)
    layers = critics["params"]
    count = layers["Dense_0"]["kernel"].shape[0]
    one = lambda i: {name: {k: w[i] for k, w in layer.items()} for name, layer in layers.items()}
    return np.stack([_mlp(one(i), x, 3)[:, 0] for i in range(count)])


def _mean_action(policy, obs):
    """The deterministic actor: tanh of the mean network (TD3/DDPG, Appendix E)."""
    return np.tanh(_mlp(policy["params"]["mean"], obs, 2))


def _squashed_sample(policy, obs, eps):
    """SAC's tanh-squashed Gaussian: a = tanh(loc + std·ε), std = softplus + 1e-3, log π(a|s)."""
    loc = _mlp(policy["params"]["mean"], obs, 2)
    std = np.log1p(np.exp(_mlp(policy["params"]["std"], obs, 2))) + 1e-3
    u = loc + std * eps
    log_prob = np.sum(-0.5 * eps ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
                      - np.log(1.0 - np.tanh(u) ** 2), axis=-1)
    return np.tanh(u), log_prob


def _deterministic_targets(target_policy, target_critic, batch, noise, *, mask=True):
    """TD3 (Fujimoto et al. 2018, eq. 15 and Alg. 1) and DDPG: y = c·r + γ (1 - d) min_i
    Q'_i(s', clip(μ'(s') + clip(ε, -c_ε, c_ε), -1, 1)); DDPG's ``noise`` is zero and its
    one critic its own minimum. ``mask=False``: the planted bug, bootstrapping everywhere."""
    next_action = np.clip(_mean_action(target_policy, batch["next_obs"]) + noise, -1.0, 1.0)
    next_value = np.min(_q(target_critic, batch["next_obs"], next_action), axis=0)
    keep = 1.0 - batch["terminated"] if mask else 1.0
    return REWARD_SCALE * batch["reward"] + GAMMA * keep * next_value


def _row_losses(critic, batch, targets):
    """Eq. (11) per row, the sum over critics: 0.5 Σ_i (Q_i(s, a) - y)², [B]."""
    return 0.5 * np.sum((_q(critic, batch["obs"], batch["action"]) - targets) ** 2, axis=0)


# --- the agents -------------------------------------------------------------------------------

def _agent(algo, num_critics):
    config = TrainConfig(env="point_mass", algo=algo, hidden_size=HIDDEN, critic_layers=3,
                         policy_layers=2, num_critics=num_critics, action_cube=True)
    return agents.family(algo).make(algo, config, OBS, ACT)


def _params(nets, seed):
    """Initial parameters, each array moved by noise (non-zero biases, critics far apart)."""
    rng = np.random.default_rng(seed)
    jiggle = lambda tree, scale: jax.tree_util.tree_map(
        lambda x: x + jnp.asarray(scale * rng.normal(size=x.shape), x.dtype), tree)
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    critic = jiggle(nets.critic_init(keys[0]), 0.3)
    target_critic = jiggle(nets.critic_init(keys[1]), 0.3)
    policy = jiggle(nets.policy_init(keys[2]), 0.3)
    target_policy = jiggle(nets.policy_init(keys[3]), 0.3)
    return critic, target_critic, policy, target_policy


def _batch():
    """Four transitions: a termination, a time-limit truncation, two plain steps."""
    rng = np.random.default_rng(7)
    return dict(obs=rng.normal(size=(4, OBS)), action=rng.uniform(-0.9, 0.9, size=(4, ACT)),
                reward=np.array([1.5, -1.0, 0.5, 2.0]),
                next_obs=rng.normal(scale=1.5, size=(4, OBS)),
                terminated=np.array([1.0, 0.0, 0.0, 0.0]),
                truncated=np.array([0.0, 1.0, 0.0, 0.0]))


def _transition(batch):
    return Transition(**{k: jnp.asarray(v, jnp.float32) for k, v in batch.items()})


ROWS = ("termination", "truncation", "plain step", "plain step")


# --- TD3 and DDPG: the critic target ----------------------------------------------------------

@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_deterministic_critic_target(algo):
    """Row by row: a termination's target is c·r alone, whatever its next state; a truncation
    bootstraps from its true next state; TD3 takes the min of its two target critics at the
    smoothed target action, DDPG its one critic at the target action itself."""
    num_critics = 2 if algo == "td3" else 1
    agent = _agent(algo, num_critics)
    nets, critic_loss = agent.extra["networks"], agent.extra["critic_loss"]
    critic, target_critic, _, target_policy = _params(nets, 1)
    values = {"gamma": GAMMA, "reward_scale": REWARD_SCALE}
    if algo == "td3":
        values.update(target_noise=TARGET_NOISE, target_noise_clip=TARGET_NOISE_CLIP)
    hyper = make_hyper(algo, values)  # ddpg's carries the default target noise, unread
    key = jax.random.PRNGKey(5)
    batch = _batch()
    one_row = lambda b: {k: v[b:b + 1] for k, v in batch.items()}
    loss = jax.jit(lambda b, k: critic_loss(critic, target_critic, target_policy, hyper, b, k))

    c, t, tp = _np(critic), _np(target_critic), _np(target_policy)
    noise = np.zeros((1, ACT))
    if algo == "td3":  # the noise the agent draws from the key, clipped (TD3's smoothing)
        noise = np.clip(TARGET_NOISE * np.asarray(jax.random.normal(key, (1, ACT)), np.float64),
                        -TARGET_NOISE_CLIP, TARGET_NOISE_CLIP)
    for b, what in enumerate(ROWS):
        row = one_row(b)
        want = _row_losses(c, row, _deterministic_targets(tp, t, row, noise))[0]
        got = float(loss(_transition(row), key))
        np.testing.assert_allclose(got, want, rtol=2e-5, err_msg=f"{algo}, {what}")
    # The comparison sees a missing terminal mask: on the terminal row its loss moves far.
    term = one_row(0)
    unmasked = _row_losses(c, term, _deterministic_targets(tp, t, term, noise, mask=False))[0]
    masked = _row_losses(c, term, _deterministic_targets(tp, t, term, noise))[0]
    assert abs(unmasked - masked) > 0.05 * masked, (unmasked, masked)
    # And directly: moving a termination's next state changes nothing, a truncation's does.
    moved = lambda b: float(loss(_transition(dict(one_row(b), next_obs=np.full((1, OBS), 3.0))),
                                 key))
    base = lambda b: float(loss(_transition(one_row(b)), key))
    np.testing.assert_allclose(moved(0), base(0), rtol=1e-6)
    assert abs(moved(1) - base(1)) > 0.05 * base(1), (moved(1), base(1))


# --- the actors' objectives -------------------------------------------------------------------

@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_deterministic_actor_ascends_the_first_critic(algo):
    """TD3's actor maximizes Q_1(s, μ(s)) (Fujimoto et al. 2018, Alg. 1: "∇_a Q_θ1"), not the
    min or the mean of its critics; DDPG's its one critic."""
    num_critics = 2 if algo == "td3" else 1
    agent = _agent(algo, num_critics)
    nets, actor_loss = agent.extra["networks"], agent.extra["actor_loss"]
    critic, _, policy, _ = _params(nets, 2)
    if algo == "td3":  # the first critic the larger: its Q is neither the min nor the mean
        critic["params"]["Dense_3"]["bias"] = critic["params"]["Dense_3"]["bias"].at[0].add(1.0)
    obs = _batch()["obs"]
    q = _q(_np(critic), obs, _mean_action(_np(policy), obs))  # [num_critics, B]
    got = float(jax.jit(actor_loss)(policy, critic, jnp.asarray(obs, jnp.float32)))
    np.testing.assert_allclose(got, -np.mean(q[0]), rtol=2e-5)
    if algo == "td3":  # the check can tell the first critic from the min and the mean
        assert abs(np.mean(q[0]) - np.mean(np.min(q, axis=0))) > 0.05, q
        assert abs(np.mean(q[0]) - np.mean(q)) > 0.05, q


@pytest.mark.parametrize("algo", ["sac", "gnc-vp", "gnc"])
def test_sac_family_actor_takes_the_min_of_the_critics(algo):
    """The actor's objective is mean_b [α log π(a|s) - min_i V_i(s, a)] with a reparameterized
    a: V_i = Q_i for sac and gnc-vp, eq. (14)'s Q_i - β/√|A| Σ_j ∂Q_i/∂a_j for gnc (β = 0.5),
    the min over the twin critics per sample (TD3's clipped double Q, as SAC uses it)."""
    agent = _agent(algo, 2)
    nets, actor_loss = agent.extra["networks"], agent.extra["actor_loss"]
    assert nets.squash  # the default policy: SAC's tanh-squashed Gaussian
    critic, _, policy, _ = _params(nets, 3)
    beta = 0.5
    hyper = make_hyper(algo, {} if algo == "sac" else {"beta": beta})
    obs = _batch()["obs"]
    key = jax.random.PRNGKey(9)
    eps = np.asarray(jax.random.normal(key, (obs.shape[0], ACT)), np.float64)  # the sampler's
    action, log_prob = _squashed_sample(_np(policy), obs, eps)
    c = _np(critic)
    value = _q(c, obs, action)
    if algo == "gnc":  # Σ_j ∂Q_i/∂a_j by central differences, in float64
        h = 1e-6
        ones = np.ones_like(action)
        slope = (_q(c, obs, action + h * ones) - _q(c, obs, action - h * ones)) / (2 * h)
        value = value - beta / np.sqrt(ACT) * slope
    want = np.mean(ALPHA * log_prob - np.min(value, axis=0))
    (got, _) = jax.jit(actor_loss)(policy, critic, jnp.float32(ALPHA), hyper,
                                   jnp.asarray(obs, jnp.float32), key)
    np.testing.assert_allclose(float(got), want, rtol=2e-5, atol=1e-5)
    # The check can tell the min from the max (or the first critic's alone).
    with_max = np.mean(ALPHA * log_prob - np.max(value, axis=0))
    assert abs(with_max - want) > 0.05, (with_max, want)
