"""TD3+BC (Fujimoto & Gu 2021) and GNC-BC (Sec. 4.4): one deterministic actor, the policy
network's tanh mean, trained against twin critics.

* ``td3-bc``: the target ``r + γ min_i Q'_i(s', π'(s') + clipped noise)``; the actor maximizes
  ``λ Q_1(s, π(s)) - (π(s) - a)²`` with ``λ = α / mean|Q_1|``, every ``policy_freq`` updates,
  with soft target updates then.
* ``gnc-bc``: each target critic's value penalized by eq. (12) before the minimum; the actor
  maximizes eq. (16), ``λ [Q_1 - β/√|A| Σ_i ∂Q_1/∂a_i] - (π(s) - a)²``, with ``λ`` of eq. (17),
  ``ξ / mean|Q_1|``; targets copied every ``target_period`` (100) updates as App. G says.

As in TD3+BC's code, mean|Q| is taken at the policy's actions and held constant (no gradient),
and the behaviour-cloning term is the mean squared error over the batch and the action.
"""
import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gnc_brax import gnc
from gnc_brax.agents.base import PERIOD, POSITIVE_INT, UNIT, Agent, hyper, setting
from gnc_brax.agents.shared import OfflineCommonHyper, OfflineNetworkSettings
from gnc_brax.networks import make_networks
from gnc_brax.updates import (adam_init, adam_step, every, first_critic, target_update,
                              where_tree)

ALGOS = ("gnc-bc", "td3-bc")
ONLINE = False
MIN_Q_SCALE = 1e-6  # keeps λ finite while a fresh critic outputs exactly zero


@dataclasses.dataclass(frozen=True)
class Settings(OfflineNetworkSettings):
    action_cube: bool = setting(False, "critic input [s, a, a^3] (None: the env's)")
    policy_freq: int = setting(1, "critic updates per actor update (TD3's delay)",
                               range=POSITIVE_INT)
    pr_gradient: str = setting("exact", "gradient of eq. (16)'s GNC term: exact or diag "
                                        "(eq. 15)", choices=("exact", "diag"), algos=("gnc-bc",))


@struct.dataclass
class Hyper(OfflineCommonHyper):
    beta: float = hyper(0.05, "GNC weight β of eqs. (12) and (16)", algos=("gnc-bc",))
    xi: float = hyper(2.5, "ξ of eq. (17): λ = ξ / mean|Q|", algos=("gnc-bc",))
    alpha: float = hyper(2.5, "TD3+BC's α: λ = α / mean|Q|", algos=("td3-bc",))
    tau: float = hyper(0.005, "target update rate (1: copy)", UNIT)
    target_period: float = hyper(1, "updates between target updates (App. G: hard copies "
                                     "every 100)", PERIOD)
    policy_noise: float = hyper(0.2, "std of TD3's target policy smoothing noise")
    noise_clip: float = hyper(0.5, "clip of the target policy smoothing noise")


DEFAULTS = {
    # Sec. 4.4 and App. G; ξ after TD3+BC's α. a' = π_θ'(s') exactly as eq. (12): no smoothing.
    # App. E's critic: 3 hidden layers on [s, a, a^3] (None: the env's, as online).
    "gnc-bc": dict(tau=1.0, target_period=100, policy_noise=0.0, critic_layers=3,
                   action_cube=None, normalize_obs=True),
    # Fujimoto & Gu 2021.
    "td3-bc": dict(normalize_obs=True, policy_freq=2),
}
REQUIRES = {}


def make(algo: str, config, obs_size: int, action_size: int) -> Agent:
    gnc_terms = algo == "gnc-bc"
    nets = make_networks(obs_size, action_size, hidden_size=config.hidden_size,
                         critic_layers=config.critic_layers, policy_layers=config.policy_layers,
                         num_critics=config.num_critics, action_cube=config.action_cube)
    q_fn = nets.critic_apply_one

    def init(key, hyper):
        k_policy, k_critic = jax.random.split(key)
        policy = nets.policy_init(k_policy)
        critic = nets.critic_init(k_critic)
        return dict(policy=policy, target_policy=policy, critic=critic, target_critic=critic,
                    policy_opt=adam_init(policy, hyper.lr_actor),
                    critic_opt=adam_init(critic, hyper.lr_critic))

    def critic_loss(critic, params, hyper, batch, key):
        next_action = nets.deterministic(params["target_policy"], batch.next_obs)
        noise = jnp.clip(hyper.policy_noise * jax.random.normal(key, next_action.shape),
                         -hyper.noise_clip, hyper.noise_clip)
        next_action = jnp.clip(next_action + noise, -1.0, 1.0)
        if gnc_terms:
            next_q, _ = jax.vmap(gnc.penalized_target, in_axes=(None, 0, None, None, None))(
                q_fn, params["target_critic"], batch.next_obs, next_action, hyper.beta)
        else:
            next_q = nets.critic_apply(params["target_critic"], batch.next_obs, next_action)
        target = jax.lax.stop_gradient(
            hyper.reward_scale * batch.reward
            + hyper.gamma * (1.0 - batch.terminated) * jnp.min(next_q, axis=0))
        q = nets.critic_apply(critic, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0)), jnp.mean(q[0])

    def actor_loss(policy, critic, hyper, batch):
        action = nets.deterministic(policy, batch.obs)
        if gnc_terms:
            value, q = gnc.regularized_value(q_fn, first_critic(critic), batch.obs, action,
                                             hyper.beta, config.pr_gradient)
            weight = hyper.xi
        else:
            q = value = q_fn(first_critic(critic), batch.obs, action)
            weight = hyper.alpha
        lam = weight / jnp.maximum(jax.lax.stop_gradient(jnp.mean(jnp.abs(q))), MIN_Q_SCALE)
        bc = jnp.mean((action - batch.action) ** 2)
        return bc - lam * jnp.mean(value), (bc, lam)

    def update(params, hyper, batch, key, step):
        (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            params["critic"], params, hyper, batch, key)
        critic, critic_opt = adam_step(c_grads, params["critic_opt"], params["critic"])
        # The actor reads the critic just updated, as in TD3.
        (a_loss, (bc, lam)), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            params["policy"], critic, hyper, batch)
        policy, policy_opt = adam_step(a_grads, params["policy_opt"], params["policy"])
        actor_step = every(step, config.policy_freq)
        if config.policy_freq > 1:
            policy, policy_opt = where_tree(actor_step, (policy, policy_opt),
                                            (params["policy"], params["policy_opt"]))
        sync = actor_step & every(step, hyper.target_period)
        params = dict(policy=policy, policy_opt=policy_opt, critic=critic, critic_opt=critic_opt,
                      target_policy=target_update(params["target_policy"], policy, hyper.tau,
                                                  sync),
                      target_critic=target_update(params["target_critic"], critic, hyper.tau,
                                                  sync))
        return params, dict(critic_loss=c_loss, actor_loss=a_loss, q_mean=q_mean, bc_mse=bc,
                            lam=lam), ({"critic": c_loss, "actor": a_loss},
                                       {"critic": c_grads, "actor": a_grads})

    def act(params, hyper, obs, key):
        return nets.deterministic(params["policy"], obs)

    return Agent(init=init, update=update, act=act, health=(("critic", "actor"),) * 2)
