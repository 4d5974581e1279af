"""The SAC family: ``gnc`` (value penalty + policy regularization), ``gnc-vp`` (the penalty of
eq. 12 only), ``gnc-pr`` (the regularization of eq. 14 only) and ``sac`` (neither).

One code path serves all four. With several critics, the target penalizes each critic's value
by eq. (12) and takes the minimum after (at least as pessimistic as penalizing the minimum); the
actor applies eq. (14) to the critic it reads, the one of the lowest Q at each sample. The actor
reads the critic from before this step's critic update (as Brax's SAC does). The temperature is
the paper's fixed α unless ``learn_alpha`` (SAC's automatic entropy tuning).
"""
import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gnc_brax import gnc
from gnc_brax.agents.base import NON_NEGATIVE, POSITIVE, Agent, Critics, hyper, setting
from gnc_brax.agents.shared import (CommonHyper, NetworkSettings, critic_diagnostics,
                                    networks_of)
from gnc_brax.updates import adam_init, adam_step, global_norm, target_update

ALGOS = ("gnc", "gnc-vp", "gnc-pr", "sac")
ONLINE = True
VALUE_PENALTY = ("gnc", "gnc-vp")
POLICY_REGULARIZATION = ("gnc", "gnc-pr")


@dataclasses.dataclass(frozen=True)
class Settings(NetworkSettings):
    policy: str = setting("tanh", "paper: Gaussian with tanh mean and softplus std, the sample "
                                  "clipped to the action bounds; tanh: SAC's tanh-squashed "
                                  "Gaussian", choices=("paper", "tanh"))
    pr_gradient: str = setting("exact", "gradient of the policy regularization: exact (JAX's "
                                        "gradient of eq. 14, the full Hessian-vector product) "
                                        "or diag (eq. 15 as printed: Hessian diagonal only)",
                               choices=("exact", "diag"), algos=POLICY_REGULARIZATION)
    learn_alpha: bool = setting(False, "learn the temperature (SAC's automatic entropy tuning) "
                                       "instead of the paper's fixed alpha")


@struct.dataclass
class Hyper(CommonHyper):
    beta: float = hyper(0.05, "GNC weight β of eqs. (12) and (14) (Table 1: 0.05)",
                        algos=("gnc", "gnc-vp", "gnc-pr"))
    alpha: float = hyper(0.1, "temperature α, fixed unless --learn_alpha (Table 1: 0.1); the "
                              "initial value if learned", NON_NEGATIVE,
                         initial_with="learn_alpha")
    lr_alpha: float = hyper(3e-4, "temperature learning rate with --learn_alpha", POSITIVE)


DEFAULTS = {}
REQUIRES = {"lr_alpha": "learn_alpha"}  # read only with that setting on


def losses(algo: str, config, nets, action_size: int):
    """-> (critic_loss, actor_loss, alpha_loss) of ``algo``: eq. (11) with eq. (12)'s target,
    minus eq. (14), SAC's temperature loss (Brax's ``losses.py`` of its SAC, as functions)."""
    use_vp, use_pr = algo in VALUE_PENALTY, algo in POLICY_REGULARIZATION
    q_fn = nets.critic_apply_one
    target_entropy = -float(action_size)

    def critic_loss(critic, target_critic, policy, alpha, hyper, batch, key):
        """Eq. (11) with the target of eq. (12) and SAC's entropy term; ``batch`` normalized."""
        next_action, next_log_prob = nets.sample(policy, batch.next_obs, key)
        terms = {}
        if use_vp:
            next_q, norm = jax.vmap(gnc.penalized_target, in_axes=(None, 0, None, None, None))(
                q_fn, target_critic, batch.next_obs, next_action, hyper.beta)
            # The penalty's size against the target critics' own values (mechanism metrics).
            terms = {"critic_gnc_term": hyper.beta * jnp.mean(norm),
                     "critic_q_term": jnp.mean(jnp.abs(next_q + hyper.beta * norm))}
        else:
            next_q = nets.critic_apply(target_critic, batch.next_obs, next_action)
        next_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
        # A termination does not bootstrap; a time-limit truncation does, from the true next_obs.
        target = jax.lax.stop_gradient(hyper.reward_scale * batch.reward
                                       + hyper.gamma * (1.0 - batch.terminated) * next_value)
        q = nets.critic_apply(critic, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0)), jax.lax.stop_gradient(terms)

    def actor_loss(policy, critic, alpha, hyper, obs, key):
        """Minus eq. (14) with SAC's entropy term, ``a`` reparameterized. Aux: (log pi [B], the
        regularizer's size against Q's)."""
        action, log_prob = nets.sample(policy, obs, key)
        terms = {}
        if use_pr:
            value, q = jax.vmap(gnc.regularized_value, in_axes=(None, 0, None, None, None, None))(
                q_fn, critic, obs, action, hyper.beta, config.pr_gradient)
            # Eq. (14) of the critic the actor reads, min_i Q_i: per sample, the critic of the
            # lowest Q. Chosen on Q, not on the regularized values, which would prefer the
            # critic whose Σ ∂Q/∂a is larger, a push eq. (14) does not have (README, "What β does").
            lowest = jnp.argmin(jax.lax.stop_gradient(q), axis=0)
            value = jnp.take_along_axis(value, lowest[None], axis=0)[0]
            q = jnp.take_along_axis(q, lowest[None], axis=0)[0]
            terms = jax.lax.stop_gradient({"actor_gnc_term": jnp.mean(jnp.abs(q - value)),
                                           "actor_q_term": jnp.mean(jnp.abs(q))})
        else:
            value = jnp.min(nets.critic_apply(critic, obs, action), axis=0)
        return jnp.mean(alpha * log_prob - value), (log_prob, terms)

    def alpha_loss(log_alpha, log_prob):
        """SAC's automatic temperature: keeps the entropy near -|A|."""
        return jnp.mean(jnp.exp(log_alpha) * jax.lax.stop_gradient(-log_prob - target_entropy))

    return critic_loss, actor_loss, alpha_loss


def make(algo: str, config, obs_size: int, action_size: int) -> Agent:
    nets = networks_of(config, obs_size, action_size, squash=config.policy == "tanh")
    critic_loss, actor_loss, alpha_loss = losses(algo, config, nets, action_size)

    def alpha_of(state, hyper):
        return jnp.exp(state["log_alpha"]) if config.learn_alpha else hyper.alpha

    def init(key, hyper):
        k_policy, k_critic = jax.random.split(key, 4)[:2]  # the trainer takes the other two
        policy, critic = nets.policy_init(k_policy), nets.critic_init(k_critic)
        state = dict(policy=policy, policy_opt=adam_init(policy, hyper.lr_actor), critic=critic,
                     target_critic=critic, critic_opt=adam_init(critic, hyper.lr_critic))
        if config.learn_alpha:
            log_alpha = jnp.log(hyper.alpha)
            state.update(log_alpha=log_alpha, alpha_opt=adam_init(log_alpha, hyper.lr_alpha))
        return state

    def update(state, hyper, batch, key, step):
        k_critic, k_actor = jax.random.split(key)
        alpha = alpha_of(state, hyper)
        (c_loss, c_terms), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            state["critic"], state["target_critic"], state["policy"], alpha, hyper, batch,
            k_critic)
        critic, critic_opt = adam_step(c_grads, state["critic_opt"], state["critic"])
        (a_loss, (log_prob, a_terms)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state["policy"], state["critic"], alpha, hyper, batch.obs, k_actor)
        policy, policy_opt = adam_step(a_grads, state["policy_opt"], state["policy"])
        new = dict(state, policy=policy, policy_opt=policy_opt, critic=critic,
                   critic_opt=critic_opt,
                   target_critic=target_update(state["target_critic"], critic, hyper.tau))
        if config.learn_alpha:
            grad = jax.grad(alpha_loss)(state["log_alpha"], log_prob)
            new["log_alpha"], new["alpha_opt"] = adam_step(grad, state["alpha_opt"],
                                                           state["log_alpha"])
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "entropy": -jnp.mean(log_prob)}
        if config.mechanism_metrics:
            metrics.update(critic_grad_norm=global_norm(c_grads),
                           actor_grad_norm=global_norm(a_grads), **c_terms, **a_terms)
        return new, metrics, ({"critic": c_loss, "actor": a_loss},
                              {"critic": c_grads, "actor": a_grads})

    def explore(state, hyper, obs, key):
        return nets.sample(state["policy"], obs, key)[0]

    def act(state, hyper, obs, key=None):
        return nets.deterministic(state["policy"], obs)

    def lowest_q(state, obs, action):
        return jnp.min(nets.critic_apply(state["critic"], obs, action), axis=0)

    def actor_loss_and_log_prob(*args):  # the loss and its log π, without the term sizes
        loss, (log_prob, _) = actor_loss(*args)
        return loss, log_prob

    # The targets' estimate and the actor's critic are both min_i Q_i (eq. 14 ascends the lowest
    # critic per sample, and min's gradient is the lowest's).
    critics = Critics(value=lowest_q, actor_q=lowest_q, alpha=alpha_of,
                      policy=lambda state, hyper, obs, key: nets.sample(state["policy"], obs, key))
    return Agent(init=init, update=update, act=act, explore=explore, critics=critics,
                 health=(("critic", "actor"), ("critic", "actor")),
                 report=lambda state, hyper: {"alpha": alpha_of(state, hyper)},
                 diagnostics=lambda state, obs, action: critic_diagnostics(
                     nets, state["critic"], obs, action),
                 saved=lambda state: {k: state[k] for k in ("policy", "critic", "target_critic",
                                                            "log_alpha") if k in state},
                 extra=dict(networks=nets, critic_loss=lambda *a: critic_loss(*a)[0],
                            actor_loss=actor_loss_and_log_prob))
