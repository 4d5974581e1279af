"""``make_losses(config, networks)``: the critic, actor and temperature losses as pure closures.

One code path serves every algorithm of the SAC family: ``gnc`` uses both GNC terms, ``gnc-vp``
only the value penalty (eq. 12), ``gnc-pr`` only the policy regularization (eq. 14), ``sac``
neither. With several critics, each critic's (penalized) value is formed first and the minimum
taken after, in the target and in the actor objective alike.

``td3`` and ``ddpg`` have deterministic actors (the policy network's tanh mean, Appendix E) and
a target actor; TD3 adds target policy smoothing, its clipped double Q is the minimum over the
critics, and its actor ascends the first critic.
"""
import jax
import jax.numpy as jnp

from gnc_brax import gnc
from gnc_brax.config import TrainConfig
from gnc_brax.networks import Networks


def make_losses(config: TrainConfig, networks: Networks):
    use_vp = config.use_value_penalty
    use_pr = config.use_policy_regularization
    q_fn = networks.critic_apply_one
    target_entropy = -float(networks.action_size)

    def critic_loss(critic_params, target_critic_params, policy_params, alpha, hyper, batch, key):
        """Eq. (11) with the target of eq. (12) and SAC's entropy term; ``batch`` is normalized.
        For td3/ddpg, ``policy_params`` are the target actor's."""
        if config.deterministic:
            next_action = networks.deterministic(policy_params, batch.next_obs)
            if config.algo == "td3":
                next_action = smoothed_target_action(next_action, key, hyper.target_noise,
                                                     hyper.target_noise_clip)
            next_log_prob = jnp.zeros(next_action.shape[:-1])
            alpha = 0.0
        else:
            next_action, next_log_prob = networks.sample(policy_params, batch.next_obs, key)
        if use_vp:
            next_q, _ = jax.vmap(gnc.penalized_target, in_axes=(None, 0, None, None, None))(
                q_fn, target_critic_params, batch.next_obs, next_action, hyper.beta)
        else:
            next_q = networks.critic_apply(target_critic_params, batch.next_obs, next_action)
        next_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
        # A termination does not bootstrap; a time-limit truncation does, from the true next_obs.
        target = (hyper.reward_scale * batch.reward
                  + hyper.gamma * (1.0 - batch.terminated) * next_value)
        target = jax.lax.stop_gradient(target)
        q = networks.critic_apply(critic_params, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0))

    def actor_loss(policy_params, critic_params, alpha, hyper, obs, key):
        """Minus eq. (14) with SAC's entropy term, ``a`` reparameterized. Aux: log pi [B]."""
        if config.deterministic:
            action = networks.deterministic(policy_params, obs)
            first = jax.tree_util.tree_map(lambda x: x[0], critic_params)
            q = networks.critic_apply_one(first, obs, action)
            return -jnp.mean(q), jnp.zeros(q.shape)
        action, log_prob = networks.sample(policy_params, obs, key)
        if use_pr:
            value, _ = jax.vmap(gnc.regularized_value, in_axes=(None, 0, None, None, None, None))(
                q_fn, critic_params, obs, action, hyper.beta, config.pr_gradient)
        else:
            value = networks.critic_apply(critic_params, obs, action)
        return jnp.mean(alpha * log_prob - jnp.min(value, axis=0)), log_prob

    def alpha_loss(log_alpha, log_prob):
        """SAC's automatic temperature: keeps the entropy near -|A|."""
        return jnp.mean(jnp.exp(log_alpha) * jax.lax.stop_gradient(-log_prob - target_entropy))

    return critic_loss, actor_loss, alpha_loss


def smoothed_target_action(action, key, noise_std, noise_clip):
    """TD3's target policy smoothing: clipped Gaussian noise on the target action."""
    noise = jnp.clip(noise_std * jax.random.normal(key, action.shape), -noise_clip, noise_clip)
    return jnp.clip(action + noise, -1.0, 1.0)


def exploration_action(action, key, noise_std):
    """A deterministic actor's behaviour action: Gaussian noise, clipped to the bounds."""
    return jnp.clip(action + noise_std * jax.random.normal(key, action.shape), -1.0, 1.0)
