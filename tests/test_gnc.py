"""The paper's two terms: against finite differences, and the losses and the policy gradient
against eqs. (12) and (14) written from scratch, all in float64."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import gnc
from gnc_brax import agents
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax.networks import make_networks

OBS, ACT, B = 5, 3, 4


def _f64(tree):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _setup(action_cube=True, squash=True, num_critics=2, layer_norm=False):
    nets = make_networks(OBS, ACT, hidden_size=16, critic_layers=3, policy_layers=2,
                         num_critics=num_critics, action_cube=action_cube, squash=squash,
                         layer_norm=layer_norm)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(1), 4)
    critic = _f64(nets.critic_init(k1))
    policy = _f64(nets.policy_init(k2))
    obs = jax.random.normal(k3, (B, OBS), jnp.float64)
    action = jax.random.uniform(k4, (B, ACT), jnp.float64, -0.9, 0.9)
    return nets, critic, policy, obs, action


def _fd_action_grad(q_one, obs, action, eps=1e-6):
    """Central differences of q[b] in each action coordinate: [B, A]."""
    cols = []
    for i in range(action.shape[-1]):
        e = jnp.zeros_like(action).at[:, i].set(eps)
        cols.append((q_one(obs, action + e) - q_one(obs, action - e)) / (2 * eps))
    return jnp.stack(cols, -1)


@pytest.mark.parametrize("action_cube", [True, False])
def test_value_penalty_matches_finite_differences(x64, action_cube):
    nets, critic, _, obs, action = _setup(action_cube=action_cube)
    first = jax.tree_util.tree_map(lambda x: x[0], critic)
    q_one = jax.jit(lambda o, a: nets.critic_apply_one(first, o, a))
    beta = 0.3
    penalized, norm = jax.jit(lambda o, a: gnc.penalized_target(
        nets.critic_apply_one, first, o, a, beta))(obs, action)
    fd_norm = jnp.linalg.norm(_fd_action_grad(q_one, obs, action), axis=-1)
    np.testing.assert_allclose(norm, fd_norm, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(penalized, q_one(obs, action) - beta * fd_norm, rtol=1e-6,
                               atol=1e-9)


def test_gradient_sum_matches_finite_differences(x64):
    nets, critic, _, obs, action = _setup()
    first = jax.tree_util.tree_map(lambda x: x[0], critic)
    q_one = jax.jit(lambda o, a: nets.critic_apply_one(first, o, a))
    beta = 0.2
    value, q = jax.jit(lambda o, a: gnc.regularized_value(
        nets.critic_apply_one, first, o, a, beta))(obs, action)
    fd_sum = jnp.sum(_fd_action_grad(q_one, obs, action), axis=-1)
    np.testing.assert_allclose(value, q - beta / np.sqrt(ACT) * fd_sum, rtol=1e-6, atol=1e-9)


def _flatten(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.concatenate([x.ravel() for x in leaves])


# --- eqs. (12) and (14) from scratch, per sample, in float64 ---------------------------------
# Written from the paper and Appendix E, not from our code: the networks as plain matrix
# products on the parameter arrays, ∇_a Q by jax.grad and the action Hessian by jax.hessian of
# one sample's Q, the tanh-Gaussian sample and its log-density by hand; the target's minimum over
# critics taken after penalising each, the actor's eq. (14) that of the critic of the lowest Q.

def _ref_mlp(p, x, layers, layer_norm=False):
    for i in range(layers):
        x = x @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"]
        if layer_norm:
            ln = p[f"LayerNorm_{i}"]
            centred = x - jnp.mean(x)
            x = centred / jnp.sqrt(jnp.mean(centred ** 2) + 1e-6) * ln["scale"] + ln["bias"]
        x = jnp.maximum(x, 0.0)
    return x @ p[f"Dense_{layers}"]["kernel"] + p[f"Dense_{layers}"]["bias"]


def _ref_q(critic, s, a, cube, layer_norm):
    """One critic, one sample: Q(s, a) on [s, a, a³] (or [s, a])."""
    x = jnp.concatenate([s, a, a ** 3] if cube else [s, a])
    return _ref_mlp(critic["params"], x, 3, layer_norm)[0]


def _ref_sample(policy, s, eps):
    """SAC's tanh-squashed Gaussian: a = tanh(loc + std·ε), and log π(a|s)."""
    loc = _ref_mlp(policy["params"]["mean"], s, 2)
    std = jnp.log1p(jnp.exp(_ref_mlp(policy["params"]["std"], s, 2))) + 1e-3  # softplus + MIN_STD
    u = loc + std * eps
    a = jnp.tanh(u)
    log_prob = jnp.sum(-0.5 * eps ** 2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi)
                       - jnp.log(1.0 - jnp.tanh(u) ** 2))
    return a, log_prob


def _critics(critic):
    n = jax.tree_util.tree_leaves(critic)[0].shape[0]
    return [jax.tree_util.tree_map(lambda x: x[i], critic) for i in range(n)]


def _ref_critic_loss(critic, target, policy, batch, eps, alpha, beta, gamma, cube, ln):
    """Eq. (11) with eq. (12)'s target: r + γ(1-d)[min_i (Q'_i - β‖∇_a' Q'_i‖) - α log π]."""
    def target_of(s, r, done, s2, e):
        a2, log_prob = _ref_sample(policy, s2, e)
        penalised = []
        for t in _critics(target):
            grad = jax.grad(_ref_q, argnums=2)(t, s2, a2, cube, ln)
            penalised.append(_ref_q(t, s2, a2, cube, ln) - beta * jnp.sqrt(jnp.sum(grad ** 2)))
        return r + gamma * (1 - done) * (jnp.min(jnp.stack(penalised)) - alpha * log_prob)

    y = jax.lax.stop_gradient(jax.vmap(target_of)(batch.obs, batch.reward, batch.terminated,
                                                  batch.next_obs, eps))
    per_critic = [jax.vmap(lambda s, a: _ref_q(c, s, a, cube, ln))(batch.obs, batch.action)
                  for c in _critics(critic)]
    return 0.5 * jnp.mean(sum((q - y) ** 2 for q in per_critic))


def _ref_regularized(critic, s, a, beta, cube, ln):
    """Eq. (14) per critic: Q(s, a) - β/√|A| Σ_j ∂Q/∂a_j."""
    return jnp.stack([_ref_q(c, s, a, cube, ln) - beta / jnp.sqrt(a.shape[0]) * jnp.sum(
        jax.grad(_ref_q, argnums=2)(c, s, a, cube, ln)) for c in _critics(critic)])


def _ref_actor(policy, critic, obs, eps, alpha, beta, cube, ln):
    """The actor loss, mean_b [α log π(a|s) - eq. (14) of Q_i*], i* the critic of the lowest Q
    at that sample, and its policy gradient by the chain rule: α ∂log π/∂θ - [∇_a Q_i* -
    β/√|A| H_i*·1] ∂a/∂θ, H the action Hessian (jax.hessian of one sample's Q)."""
    def lowest_q(s, a_b):
        return jnp.argmin(jnp.stack([_ref_q(c, s, a_b, cube, ln) for c in _critics(critic)]))

    def per_sample(s, e):
        a, log_prob = _ref_sample(policy, s, e)
        return alpha * log_prob - _ref_regularized(critic, s, a, beta, cube, ln)[lowest_q(s, a)]

    loss = jnp.mean(jax.vmap(per_sample)(obs, eps))
    actions = lambda p: jax.vmap(lambda s, e: _ref_sample(p, s, e)[0])(obs, eps)
    a = actions(policy)

    def action_cotangent(s, a_b):
        i = lowest_q(s, a_b)
        c = jax.tree_util.tree_map(lambda x: x[i], critic)
        grad = jax.grad(_ref_q, argnums=2)(c, s, a_b, cube, ln)
        hess = jax.hessian(_ref_q, argnums=2)(c, s, a_b, cube, ln)
        return grad - beta / jnp.sqrt(a_b.shape[0]) * hess @ jnp.ones_like(a_b)

    g = jax.vmap(action_cotangent)(obs, a)
    _, pull = jax.vjp(actions, policy)
    (through_q,) = pull(-g / obs.shape[0])
    through_log_prob = jax.grad(lambda p: alpha * jnp.mean(jax.vmap(
        lambda s, e: _ref_sample(p, s, e)[1])(obs, eps)))(policy)
    return loss, jax.tree_util.tree_map(jnp.add, through_q, through_log_prob)


def _check_against_reference(layer_norm, action_cube, beta_sign=1.0, alpha_sign=1.0):
    nets, critic, policy, obs, action = _setup(action_cube=action_cube, layer_norm=layer_norm)
    rng = np.random.default_rng(3)
    jiggle = lambda tree: jax.tree_util.tree_map(  # non-zero biases, LayerNorm scales != 1
        lambda x: x + 0.2 * jnp.asarray(rng.normal(size=x.shape)), tree)
    critic, target, policy = jiggle(critic), jiggle(critic), jiggle(policy)
    from gnc_brax.types import Transition
    next_obs = jnp.asarray(rng.normal(size=obs.shape))
    batch = Transition(obs=obs, action=action, reward=jnp.asarray(rng.normal(size=B)),
                       next_obs=next_obs, terminated=jnp.array([0.0, 1.0, 0.0, 0.0]),
                       truncated=jnp.zeros(B))
    alpha, beta, gamma = 0.2, 0.5, 0.75  # exact in float32, as make_hyper stores them
    # The agent's own losses, on networks built as _setup's (the same modules, so the same
    # parameter trees).
    config = TrainConfig(env="point_mass", algo="gnc", hidden_size=16, critic_layers=3,
                         policy_layers=2, num_critics=2, action_cube=action_cube,
                         layer_norm=layer_norm, policy="tanh")
    agent = agents.family("gnc").make("gnc", config, OBS, ACT)
    ours = agent.extra["networks"]
    shapes = lambda init: jax.tree_util.tree_map(jnp.shape, jax.eval_shape(
        init, jax.random.PRNGKey(0)))
    assert shapes(ours.critic_init) == shapes(nets.critic_init)
    assert shapes(ours.policy_init) == shapes(nets.policy_init) and ours.squash == nets.squash
    critic_loss, actor_loss = agent.extra["critic_loss"], agent.extra["actor_loss"]
    key = jax.random.PRNGKey(11)
    eps = jax.random.normal(key, (B, ACT), jnp.float64)  # the noise our sampler draws from key
    hyper = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), make_hyper(
        "gnc", {"beta": beta_sign * beta, "gamma": gamma}))
    ours_c = lambda c: critic_loss(c, target, policy, alpha_sign * alpha, hyper, batch, key)
    ref_c = lambda c: _ref_critic_loss(c, target, policy, batch, eps, alpha, beta, gamma,
                                       action_cube, layer_norm)
    # Each side compiled as one program (eagerly, its thousands of small ops cost more).
    ours_value, ours_grads = jax.jit(jax.value_and_grad(ours_c))(critic)
    ref_value, ref_grads = jax.jit(jax.value_and_grad(ref_c))(critic)
    np.testing.assert_allclose(ours_value, ref_value, rtol=1e-9)
    for x, y in zip(jax.tree_util.tree_leaves(ours_grads), jax.tree_util.tree_leaves(ref_grads)):
        np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-12)
    (loss, _), grads = jax.jit(jax.value_and_grad(actor_loss, has_aux=True))(
        policy, critic, alpha_sign * alpha, hyper, obs, key)
    ref_loss, ref_grads = jax.jit(lambda p, c: _ref_actor(p, c, obs, eps, alpha, beta,
                                                          action_cube, layer_norm))(policy, critic)
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-9)
    for x, y in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref_grads)):
        np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-11)


@pytest.mark.parametrize("layer_norm, action_cube",
                         [(False, True), (True, True), (False, False), (True, False)])
def test_losses_and_policy_gradient_match_the_paper_from_scratch(x64, layer_norm, action_cube):
    _check_against_reference(layer_norm, action_cube)


@pytest.mark.parametrize("planted", ["beta_sign", "alpha_sign"])
def test_the_reference_check_fails_on_a_planted_bug(x64, planted):
    """Ours with the β term's sign flipped (or the entropy term's) must not pass."""
    with pytest.raises(AssertionError):
        _check_against_reference(True, True, beta_sign=-1.0 if planted == "beta_sign" else 1.0,
                                 alpha_sign=-1.0 if planted == "alpha_sign" else 1.0)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_diag_mode_keeps_only_the_hessian_diagonal(x64, layer_norm):
    """Eq. (15) as printed: ∇_a of the surrogate is ∇_a Q - c·diag(H); exact mode gives
    ∇_a Q - c·H·1. A ReLU critic on [s, a, a^3] is piecewise linear in (a, a^3), so its action
    Hessian is diagonal almost everywhere and the two modes agree; with LayerNorm it is not."""
    nets, critic, _, obs, action = _setup(layer_norm=layer_norm)
    first = jax.tree_util.tree_map(lambda x: x[0], critic)
    beta = 0.4
    c = beta / np.sqrt(ACT)
    per_sample_q = lambda a, o: nets.critic_apply_one(first, o[None], a[None])[0]
    hess = jax.jit(jax.vmap(jax.hessian(per_sample_q)))(action, obs)  # [B, A, A]
    dq = jax.jit(jax.vmap(jax.grad(per_sample_q)))(action, obs)

    @functools.cache
    def surrogate_grad(mode):
        f = lambda a: jnp.sum(gnc.regularized_value(nets.critic_apply_one, first, obs, a, beta,
                                                    mode)[0])
        return jax.jit(jax.grad(f))(action)

    diag = jnp.diagonal(hess, axis1=-2, axis2=-1)
    np.testing.assert_allclose(surrogate_grad("diag"), dq - c * diag, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(surrogate_grad("exact"), dq - c * jnp.sum(hess, -1), rtol=1e-6,
                               atol=1e-9)
    off_diagonal = hess - jnp.einsum("bi,ij->bij", diag, jnp.eye(ACT))
    if layer_norm:
        assert float(jnp.max(jnp.abs(off_diagonal))) > 1e-6
        assert not np.allclose(surrogate_grad("diag"), surrogate_grad("exact"))
    else:
        np.testing.assert_allclose(off_diagonal, 0.0, atol=1e-12)
        np.testing.assert_allclose(surrogate_grad("diag"), surrogate_grad("exact"), atol=1e-12)
    v_exact = gnc.regularized_value(nets.critic_apply_one, first, obs, action, beta, "exact")[0]
    v_diag = gnc.regularized_value(nets.critic_apply_one, first, obs, action, beta, "diag")[0]
    np.testing.assert_allclose(v_exact, v_diag, rtol=1e-12)


def test_safe_norm_has_zero_gradient_at_zero():
    g = jax.grad(lambda x: gnc.safe_norm(x))(jnp.zeros(3))
    assert np.all(np.isfinite(g)) and np.all(g == 0)
    np.testing.assert_allclose(gnc.safe_norm(jnp.array([3.0, 4.0])), 5.0)


def test_relu_critic_penalty_stays_finite():
    """With the paper's ReLU on Q, ∇_a Q is exactly zero where Q < 0: no NaN in the loss grads."""
    nets = make_networks(OBS, ACT, hidden_size=8, num_critics=1, q_relu=True)
    critic = nets.critic_init(jax.random.PRNGKey(0))
    critic = jax.tree_util.tree_map(lambda x: x - 10.0 if x.ndim == 2 else x, critic)  # Q < 0
    first = jax.tree_util.tree_map(lambda x: x[0], critic)
    obs, action = jnp.ones((B, OBS)), jnp.zeros((B, ACT))

    def f(params):
        return jnp.sum(gnc.penalized_target(nets.critic_apply_one, params, obs, action, 0.1)[0])

    grads = jax.jit(jax.grad(f))(first)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))


def test_without_a_cube_the_regularization_moves_no_policy(x64):
    """Sec. 5.2: without a³ a ReLU critic is piecewise linear in a, eq. (15)'s Hessian term is
    zero, and GNC's policy update is GNC-VP's, i.e. SAC's actor step. With twin critics this
    holds only if the critic is chosen on Q: choosing it on the regularized values would
    prefer, per sample, the critic of the larger Σ ∂Q/∂a (a bias eq. (14) does not have)."""
    config = TrainConfig(env="point_mass", algo="gnc", hidden_size=16, critic_layers=3,
                         policy_layers=2, num_critics=2, action_cube=False, policy="tanh")
    obs = jax.random.normal(jax.random.PRNGKey(5), (256, OBS), jnp.float64)
    grads = {}
    for algo in ("gnc", "sac"):
        agent = agents.family(algo).make(algo, config, OBS, ACT)
        nets = agent.extra["networks"]
        critic = _f64(nets.critic_init(jax.random.PRNGKey(1)))
        critic = jax.tree_util.tree_map(  # two critics that disagree on the slope
            lambda x: x + 0.5 * jnp.asarray(np.random.default_rng(7).normal(size=x.shape)),
            critic)
        policy = _f64(nets.policy_init(jax.random.PRNGKey(2)))
        hyper = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), make_hyper(
            algo, {"beta": 2.0} if algo == "gnc" else {}))
        loss = lambda p: agent.extra["actor_loss"](p, critic, 0.1, hyper, obs,
                                                   jax.random.PRNGKey(3))[0]
        grads[algo] = _flatten(jax.jit(jax.grad(loss))(policy))
    np.testing.assert_allclose(grads["gnc"], grads["sac"], rtol=1e-9, atol=1e-12)
