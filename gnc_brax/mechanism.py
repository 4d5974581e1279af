"""What GNC changes inside training, measured in the compiled programs for every online agent:
the quantities the paper's argument is about (section 4), side by side for SAC, TD3, DDPG and GNC.

* ``value_episodes``: **overestimation**, the critics' ``min_i Q_i(s_t, a_t)`` minus the return
  actually collected from ``(s_t, a_t)`` on, in the evaluation envs from the evaluation's start
  states, acting with the policy the critics evaluate (a soft agent samples, a deterministic
  one acts). The return is the one the critic's target estimates, in its units::

      G_t = c r_t + Σ_{k>t} γ^{k-t} (c r_k - α log π(a_k|s_k))      (c: reward_scale)

  so an exact SAC critic scores 0 (α = 0 for TD3/DDPG). A termination ends the sum. The rollout
  is cut, so only the first ``W = max(1, T - H)`` steps are scored, ``H = ⌈log(TAIL)/log γ⌉``
  steps after each (the rollout runs ``W + H``, past the time limit ``T`` where ``T < 2H``): the
  missing tail weighs at most ``γ^H ≤ TAIL`` of the value (REDQ's cut-off, made exact).
  ``Σ_t G_t`` is accumulated forwards, ``D_k = γ D_{k-1} + [k scored]``, ``Σ_t Y_t = Σ_k D_k y_k``,
  so nothing per step is stored and the loop stops once every episode has ended.
* ``action_gradients``: ``‖∇_a Q(s, a)‖₂`` at the policy's actions on a replay batch (mean, 95th
  percentile) and constraint (9)'s ``Σ_i ∂Q/∂a_i`` (mean), of the critic the actor ascends.
* ``policy_lipschitz``: ``‖∂π(ŝ)/∂ŝ‖₂`` (spectral norm: the local Lipschitz constant of the
  deterministic policy network in its input's units, the normalized observation ŝ; in the raw
  observation's, a constant feature's 1/std would dominate), over the evaluation's states.
* the loss gradients' sizes (``updates.global_norm``) and the GNC terms' against the Q terms
  are the agents' own update metrics.
"""
import jax
import jax.numpy as jnp

from gnc_brax.acting import episode_starts

TAIL = 0.01  # the discounted weight of the cut tail: at most this fraction of the value
VALUE_STREAM = 0x0E57  # the value episodes' keys, apart from the evaluation's


def tail_steps(gamma):
    """``H``, the steps after which ``γ^H ≤ TAIL`` (1 for γ = 0), as a traced int32."""
    gamma = jnp.asarray(gamma, jnp.float32)
    steps = jnp.ceil(jnp.log(TAIL) / jnp.log(jnp.maximum(gamma, 1e-30)))
    return jnp.maximum(jnp.where(gamma > 0, steps, 1.0), 1.0).astype(jnp.int32)


def action_gradients(q_fn, obs, action):
    """``q_fn(obs, action) -> q[B]``, the actor's critic; ``action``: the policy's. The
    gradient-norm statistics of section 4 on this batch."""
    q, vjp = jax.vjp(lambda a: q_fn(obs, a), action)
    (grad,) = vjp(jnp.ones_like(q))
    norm = jnp.sqrt(jnp.sum(grad * grad, axis=-1))
    return {"grad_a_q_policy": jnp.mean(norm),
            "grad_a_q_policy_p95": jnp.percentile(norm, 95.0),
            "grad_a_q_sum": jnp.mean(jnp.sum(grad, axis=-1))}


def spectral_norm(jacobian):
    """‖J‖₂ of each [A, S] matrix of ``jacobian[..., A, S]``: √ of J Jᵀ's largest eigenvalue."""
    gram = jnp.einsum("...as,...bs->...ab", jacobian, jacobian)
    return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(gram)[..., -1], 0.0))


def policy_lipschitz(policy):
    """``policy(obs[B, S]) -> action[B, A]`` -> ``obs -> ‖∂π/∂s‖₂ [B]``."""
    one = lambda o: policy(o[None])[0]
    return lambda obs: spectral_norm(jax.vmap(jax.jacrev(one))(obs))


def value_episodes(env, policy, critic_value, key, num_envs: int, episode_length: int, gamma,
                   alpha, reward_scale, physics=None, drawn=None) -> dict:
    """Overestimation (module docstring) over ``num_envs`` episodes.

    ``policy(obs, key) -> (action[B, A], log_prob[B])``; ``critic_value(obs, action) -> q[B]``;
    ``gamma``, ``alpha``, ``reward_scale`` may be traced. Returns the mean over envs of each
    env's mean ``Q - G`` over its scored states, its std over envs, and the mean ``G``.
    """
    horizon = tail_steps(gamma)
    window = jnp.maximum(1, episode_length - horizon)
    length = window + horizon
    k_reset, k_act = jax.random.split(key)
    state, step = episode_starts(env, k_reset, num_envs, physics, drawn)
    zeros = jnp.zeros((num_envs,))

    def body(scored):
        def advance(carry):
            t, s, alive, weight, q_sum, y_sum, first_bonus, count = carry
            action, log_prob = policy(s.obs, jax.random.fold_in(k_act, t))
            weight = gamma * weight
            if scored:  # Q and the first action's bonus of the states scored (t < W)
                q_sum = q_sum + alive * critic_value(s.obs, action)
                first_bonus = first_bonus + alive * alpha * log_prob
                count = count + alive
                weight = weight + alive
            s = step(s, action)
            y_sum = y_sum + alive * weight * (reward_scale * s.reward - alpha * log_prob)
            alive = alive * (1.0 - (s.done > 0))
            return t + 1, s, alive, weight, q_sum, y_sum, first_bonus, count
        return advance

    carry = (jnp.zeros((), jnp.int32), state, jnp.ones((num_envs,)), zeros, zeros, zeros, zeros,
             zeros)
    carry = jax.lax.while_loop(lambda c: (c[0] < window) & jnp.any(c[2] > 0), body(True), carry)
    carry = jax.lax.while_loop(lambda c: (c[0] < length) & jnp.any(c[2] > 0), body(False), carry)
    _, _, _, _, q_sum, y_sum, first_bonus, count = carry
    returns = (y_sum + first_bonus) / count  # every env scores its start state: count ≥ 1
    bias = q_sum / count - returns
    return {"overestimation": jnp.mean(bias), "overestimation_std": jnp.std(bias),
            "value_return": jnp.mean(returns)}
