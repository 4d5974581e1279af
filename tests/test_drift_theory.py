"""What each GNC term does to a policy where Q is known in closed form (README, "What β does").

Eq. (14)'s objective ``Q(a) - k Σ_i ∂Q/∂a_i`` with ``k = β/√|A|`` is, to first order,
``Q(a - k·1)``: its maximizer is the maximizer of Q moved by +k in every action dimension,
whatever Q's scale. Eq. (12)'s target ``Q - β‖∇_a Q‖`` is, to first order, the value of the
worst action within distance β: ``min_{‖δ‖≤β} Q(a + δ)``. Both are exact for the Q's below.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gnc_brax import gnc

OPTIMUM = jnp.array([0.3, -0.2, 0.5])
CURVATURE = jnp.array([2.0, 30.0, 0.5])  # the shift must not depend on it


def quadratic_q(scale):
    def q_fn(params, obs, action):
        return -scale * jnp.sum(CURVATURE * (action - OPTIMUM) ** 2, axis=-1)
    return q_fn


@pytest.mark.parametrize("scale", [0.01, 1.0, 300.0])
@pytest.mark.parametrize("mode", ["exact", "diag"])
def test_eq14_moves_the_maximizer_by_beta_over_root_a_in_every_dimension(scale, mode):
    beta = 0.05
    q_fn, obs = quadratic_q(scale), jnp.zeros((1, 2))

    def slope(action):  # d/da of the objective our actor maximizes
        return jax.grad(lambda a: gnc.regularized_value(q_fn, None, obs, a, beta, mode)[0][0])(
            action)
    shifted = (OPTIMUM + beta / np.sqrt(3))[None]
    np.testing.assert_allclose(slope(shifted), 0.0, atol=1e-4 * scale)
    assert np.all(np.abs(slope(OPTIMUM[None])) > 1e-3 * scale)  # Q's own maximizer is not it


def drift_q(x, action, gamma=0.99, steps=3000):
    """The README's Drift env: the optimal (hard) Q, infinite horizon, the time limit
    bootstrapped. The optimal policy moves x towards 0 by 0.2 a step."""
    nxt = jnp.clip(x + 0.2 * jnp.clip(action, -1, 1), -2, 2)
    t = jnp.arange(steps)
    value = 1 / (1 - gamma) - jnp.sum(
        gamma ** t * jnp.maximum(jnp.abs(nxt)[..., None] - 0.2 * (t + 1), 0.0), -1)
    return 1 - jnp.abs(nxt) + gamma * value


def test_on_drift_the_eq14_maximizer_is_the_optimal_action_nudged_up():
    """Drift's Q has a kink where the next x is 0; eq. (14)'s maximizer sits just on the side
    where ∂Q/∂a < 0: within a grid step of Q's own maximizer, never more than β above it."""
    beta, grid = 0.05, jnp.linspace(-1, 1, 4001)
    for x in (-0.15, -0.05, 0.0, 0.1):
        q = drift_q(x, grid)
        objective = q - beta * jnp.gradient(q, grid)
        best, regularized = float(grid[jnp.argmax(q)]), float(grid[jnp.argmax(objective)])
        assert best == pytest.approx(np.clip(-x / 0.2, -1, 1), abs=1e-3)
        assert best < regularized <= best + beta


def test_eq12_is_the_worst_action_within_beta_for_a_linear_q():
    w, beta = jnp.array([0.7, -1.2, 0.4]), 0.1
    q_fn = lambda params, obs, action: action @ w + 3.0
    action = jnp.array([[0.1, 0.2, -0.3]])
    target, _ = gnc.penalized_target(q_fn, None, jnp.zeros((1, 2)), action, beta)
    worst = q_fn(None, None, action - beta * w / jnp.linalg.norm(w))  # δ against the gradient
    np.testing.assert_allclose(target, worst, rtol=1e-6)
    rng = np.random.default_rng(0)  # and no δ of length β does worse
    deltas = rng.normal(size=(2000, 3))
    deltas = beta * deltas / np.linalg.norm(deltas, axis=1, keepdims=True)
    assert float(jnp.min(q_fn(None, None, action + deltas))) >= float(target[0]) - 1e-6
