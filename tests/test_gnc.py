"""The paper's two terms against finite differences in float64."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import gnc
from gnc_brax.config import TrainConfig, make_hyper
from gnc_brax.losses import make_losses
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
    q_one = lambda o, a: nets.critic_apply_one(first, o, a)
    beta = 0.3
    penalized, norm = gnc.penalized_target(nets.critic_apply_one, first, obs, action, beta)
    fd_norm = jnp.linalg.norm(_fd_action_grad(q_one, obs, action), axis=-1)
    np.testing.assert_allclose(norm, fd_norm, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(penalized, q_one(obs, action) - beta * fd_norm, rtol=1e-6,
                               atol=1e-9)


def test_gradient_sum_matches_finite_differences(x64):
    nets, critic, _, obs, action = _setup()
    first = jax.tree_util.tree_map(lambda x: x[0], critic)
    q_one = lambda o, a: nets.critic_apply_one(first, o, a)
    beta = 0.2
    value, q = gnc.regularized_value(nets.critic_apply_one, first, obs, action, beta)
    fd_sum = jnp.sum(_fd_action_grad(q_one, obs, action), axis=-1)
    np.testing.assert_allclose(value, q - beta / np.sqrt(ACT) * fd_sum, rtol=1e-6, atol=1e-9)


def _flatten(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.concatenate([x.ravel() for x in leaves])


@pytest.mark.parametrize("algo", ["gnc", "gnc-pr", "sac"])
def test_actor_gradient_matches_finite_differences(x64, algo):
    """d/dθ of the actor loss (minus eq. 14 with entropy), along random directions."""
    nets, critic, policy, obs, _ = _setup()
    config = TrainConfig(env="point_mass", algo=algo, num_critics=2)
    _, actor_loss, _ = make_losses(config, nets)
    hyper = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), make_hyper(beta=0.5))
    key = jax.random.PRNGKey(7)
    loss = lambda p: actor_loss(p, critic, 0.1, hyper, obs, key)[0]
    grad = jax.grad(loss)(policy)
    rng = np.random.default_rng(0)
    for _ in range(3):
        direction = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape)), policy)
        eps = 1e-6
        plus = jax.tree_util.tree_map(lambda p, d: p + eps * d, policy, direction)
        minus = jax.tree_util.tree_map(lambda p, d: p - eps * d, policy, direction)
        fd = (loss(plus) - loss(minus)) / (2 * eps)
        analytic = jnp.dot(_flatten(grad), _flatten(direction))
        np.testing.assert_allclose(analytic, fd, rtol=1e-5, atol=1e-8)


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
    hess = jax.vmap(jax.hessian(per_sample_q))(action, obs)  # [B, A, A]
    dq = jax.vmap(jax.grad(per_sample_q))(action, obs)

    def surrogate_grad(mode):
        f = lambda a: jnp.sum(gnc.regularized_value(nets.critic_apply_one, first, obs, a, beta,
                                                    mode)[0])
        return jax.grad(f)(action)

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

    grads = jax.grad(f)(first)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
