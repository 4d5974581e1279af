"""The paper's two terms, each per critic, over a batch.

``q_fn(params, obs[B, S], action[B, A]) -> q[B]`` is one critic. Samples are independent, so the
gradient of ``sum_b q[b]`` with respect to the batch of actions is the per-sample ``∇_a Q``.

* ``penalized_target``: eq. (12), ``Q'(s', a') - β ‖∇_{a'} Q'(s', a')‖₂``.
* ``regularized_value``: eq. (14), ``Q(s, a) - β/√|A| Σ_i ∂Q/∂a_i``, with ``a`` the policy's
  reparameterized action. Differentiating it with respect to the policy parameters gives
  ``[∇_a Q - β/√|A| H·1] ∂a/∂θ`` with ``H`` the action Hessian of Q ("exact", the default), or
  eq. (15) as printed, ``[∇_a Q - β/√|A| diag(H)] ∂a/∂θ`` ("diag").
"""
import jax
import jax.numpy as jnp


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """‖x‖₂ whose gradient at x = 0 is 0, not NaN (a ReLU critic has ∇_a Q = 0 where it is off)."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def action_gradient(q_fn, params, obs, action):
    """(q[B], ∇_a q[B, A]) for one critic."""
    q, vjp = jax.vjp(lambda a: q_fn(params, obs, a), action)
    (grad,) = vjp(jnp.ones_like(q))
    return q, grad


def penalized_target(q_fn, params, obs, action, beta):
    """Eq. (12) for one critic: (Q - β‖∇_a Q‖, ‖∇_a Q‖), each [B]."""
    q, grad = action_gradient(q_fn, params, obs, action)
    norm = safe_norm(grad)
    return q - beta * norm, norm


def gradient_sum(q_fn, params, obs, action):
    """(q[B], Σ_i ∂q/∂a_i [B]) in one forward-mode pass: the derivative along the ones vector."""
    return jax.jvp(lambda a: q_fn(params, obs, a), (action,), (jnp.ones_like(action),))


def hessian_diagonal(q_fn, params, obs, action):
    """∂²q/∂a_i² for each i: [B, A], one forward-over-reverse pass per action dimension."""
    grad_fn = lambda a: action_gradient(q_fn, params, obs, a)[1]
    eye = jnp.eye(action.shape[-1], dtype=action.dtype)

    def column(e):
        tangent = jnp.broadcast_to(e, action.shape)
        return jnp.sum(jax.jvp(grad_fn, (action,), (tangent,))[1] * tangent, axis=-1)

    return jax.vmap(column, out_axes=-1)(eye)


def regularized_value(q_fn, params, obs, action, beta, mode: str = "exact"):
    """Eq. (14) for one critic: (Q - β/√|A| Σ_i ∂Q/∂a_i, Q), each [B].

    In "diag" mode the value is the same, but its gradient with respect to the action keeps only
    the Hessian diagonal of the regularizer, as eq. (15) is printed.
    """
    scale = beta / jnp.sqrt(action.shape[-1])
    q, grad_sum = gradient_sum(q_fn, params, obs, action)
    if mode == "exact":
        return q - scale * grad_sum, q
    if mode == "diag":
        diag = jax.lax.stop_gradient(hessian_diagonal(q_fn, params, obs, action))
        moved = action - jax.lax.stop_gradient(action)  # zero, with gradient 1 in the action
        return q - scale * (jax.lax.stop_gradient(grad_sum) + jnp.sum(diag * moved, -1)), q
    raise ValueError(f"unknown policy-regularization gradient mode {mode!r}")
