"""IQL (Kostrikov et al. 2021): expectile regression of V(s) on the target critics' Q(s, a) at
dataset actions only, a TD target from V(s'), and advantage-weighted regression of the policy,
``exp(temperature · (Q - V))`` clipped at 100. The policy is Gaussian around the tanh mean (as
IQL's MuJoCo policy, not tanh-squashed); evaluation takes the mean. The order is IQL's: value,
actor (with the new value), critic (with the new value), soft target update. The actor's
learning rate decays to 0 on IQL's cosine schedule over ``num_updates``.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from gnc_brax.agents.base import OPEN_UNIT, PERIOD, POSITIVE, UNIT, Agent, hyper
from gnc_brax.agents.shared import OfflineCommonHyper, OfflineNetworkSettings
from gnc_brax.networks import MLP, make_networks, normal_log_prob
from gnc_brax.updates import (adam_init, adam_step, cosine_decay, every, target_update,
                              with_learning_rate)

ALGOS = ("iql",)
ONLINE = False


@dataclasses.dataclass(frozen=True)
class Settings(OfflineNetworkSettings):
    pass


@struct.dataclass
class Hyper(OfflineCommonHyper):
    lr_value: float = hyper(3e-4, "IQL's value-network learning rate", POSITIVE)
    tau: float = hyper(0.005, "target update rate (1: copy)", UNIT)
    target_period: float = hyper(1, "updates between target updates", PERIOD)
    expectile: float = hyper(0.7, "IQL's expectile τ", OPEN_UNIT)
    temperature: float = hyper(3.0, "IQL's inverse temperature β of the advantage weights")


# Kostrikov et al. 2021 (MuJoCo settings, rewards scaled to a 1000 return range).
DEFAULTS = {"iql": dict(reward_scale="auto")}
REQUIRES = {}

MAX_WEIGHT = 100.0  # IQL's clip of the exponentiated advantage
STD_RANGE = (math.exp(-5.0), math.exp(2.0))  # IQL clips its policy log std to [-5, 2]


def make(algo: str, config, obs_size: int, action_size: int) -> Agent:
    nets = make_networks(obs_size, action_size, hidden_size=config.hidden_size,
                         critic_layers=config.critic_layers, policy_layers=config.policy_layers,
                         num_critics=config.num_critics, action_cube=False)
    value_net = MLP((config.hidden_size,) * config.critic_layers, 1)

    def value_fn(params, obs):
        return value_net.apply(params, obs)[..., 0]

    def init(key, hyper):
        k_policy, k_critic, k_value = jax.random.split(key, 3)
        policy = nets.policy_init(k_policy)
        critic = nets.critic_init(k_critic)
        value = value_net.init(k_value, jnp.zeros((1, obs_size)))
        return dict(policy=policy, critic=critic, target_critic=critic, value=value,
                    policy_opt=adam_init(policy, hyper.lr_actor),
                    critic_opt=adam_init(critic, hyper.lr_critic),
                    value_opt=adam_init(value, hyper.lr_value))

    def value_loss(value, q, hyper, obs):
        diff = q - value_fn(value, obs)
        weight = jnp.where(diff > 0, hyper.expectile, 1.0 - hyper.expectile)
        return jnp.mean(weight * diff ** 2)

    def actor_loss(policy, advantage, hyper, batch):
        weight = jnp.minimum(jnp.exp(hyper.temperature * advantage), MAX_WEIGHT)
        loc, std = nets.policy_apply(policy, batch.obs)
        std = jnp.clip(std, *STD_RANGE)
        return -jnp.mean(weight * normal_log_prob((batch.action - jnp.tanh(loc)) / std, std))

    def critic_loss(critic, value, hyper, batch):
        target = (hyper.reward_scale * batch.reward
                  + hyper.gamma * (1.0 - batch.terminated) * value_fn(value, batch.next_obs))
        q = nets.critic_apply(critic, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum((q - jax.lax.stop_gradient(target)) ** 2, axis=0))

    def update(params, hyper, batch, key, step):
        q_target = jnp.min(nets.critic_apply(params["target_critic"], batch.obs, batch.action), 0)
        v_loss, v_grads = jax.value_and_grad(value_loss)(params["value"], q_target, hyper,
                                                         batch.obs)
        value, value_opt = adam_step(v_grads, params["value_opt"], params["value"])
        advantage = q_target - value_fn(value, batch.obs)
        a_loss, a_grads = jax.value_and_grad(actor_loss)(params["policy"], advantage, hyper, batch)
        policy_opt = with_learning_rate(params["policy_opt"], cosine_decay(
            hyper.lr_actor, step, config.num_updates))
        policy, policy_opt = adam_step(a_grads, policy_opt, params["policy"])
        c_loss, c_grads = jax.value_and_grad(critic_loss)(params["critic"], value, hyper, batch)
        critic, critic_opt = adam_step(c_grads, params["critic_opt"], params["critic"])
        target = target_update(params["target_critic"], critic, hyper.tau,
                               every(step, hyper.target_period))
        params = dict(policy=policy, policy_opt=policy_opt, critic=critic, critic_opt=critic_opt,
                      target_critic=target, value=value, value_opt=value_opt)
        return params, dict(critic_loss=c_loss, actor_loss=a_loss, value_loss=v_loss,
                            q_mean=jnp.mean(q_target), advantage_mean=jnp.mean(advantage)), (
            {"value": v_loss, "actor": a_loss, "critic": c_loss},
            {"value": v_grads, "actor": a_grads, "critic": c_grads})

    def act(params, hyper, obs, key):
        return nets.deterministic(params["policy"], obs)

    return Agent(init=init, update=update, act=act, health=(("value", "actor", "critic"),) * 2)
