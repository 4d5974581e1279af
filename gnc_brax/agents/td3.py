"""The deterministic family: ``td3`` (Fujimoto et al. 2018) and ``ddpg`` (its single-critic,
undelayed, unsmoothed ancestor as in TD3's "OurDDPG").

The actor is the policy network's tanh mean (Appendix E), explored with clipped Gaussian noise;
a target actor and target critics follow by Polyak averaging. TD3 adds target policy smoothing,
its clipped double Q is the minimum over the critics, its actor ascends the first critic and,
with the targets, moves every ``policy_delay``-th update. The actor reads the critic just
updated, as both papers' code does.
"""
import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gnc_brax.agents.base import NON_NEGATIVE, POSITIVE_INT, UNIT, Agent, Critics, hyper, setting
from gnc_brax.agents.shared import (CommonHyper, NetworkSettings, critic_diagnostics,
                                    networks_of)
from gnc_brax.updates import (adam_init, adam_step, every, first_critic, global_norm,
                              target_update, where_tree)

ALGOS = ("td3", "ddpg")
ONLINE = True


@dataclasses.dataclass(frozen=True)
class Settings(NetworkSettings):
    policy_delay: int = setting(2, "td3: actor and target updates every this many critic "
                                   "updates", range=POSITIVE_INT, algos=("td3",))


@struct.dataclass
class Hyper(CommonHyper):
    # Table 1 lists τ_a = 1 for every algorithm; TD3/DDPG keep their papers' 0.005 (on
    # point_mass, CPU, 2 seeds, 20k steps: td3 60 vs 24 with τ_a = 1, ddpg 35 vs 17).
    tau_actor: float = hyper(0.005, "soft update rate of the target actor τ_a (Table 1: 1, an "
                                    "immediate copy; TD3's code: 0.005)", UNIT)
    expl_noise: float = hyper(0.2, "std of the Gaussian exploration noise (Table 1's 'var "
                                   "0.2', read as the noise scale as in TD3's code)")
    target_noise: float = hyper(0.2, "std of the target policy smoothing noise (TD3: 0.2)",
                                NON_NEGATIVE, algos=("td3",))
    target_noise_clip: float = hyper(0.5, "clip of the target policy smoothing noise (TD3: "
                                          "0.5)", NON_NEGATIVE, algos=("td3",))


DEFAULTS = {"ddpg": {"num_critics": 1}}
REQUIRES = {}


def smoothed_target_action(action, key, noise_std, noise_clip):
    """TD3's target policy smoothing: clipped Gaussian noise on the target action."""
    noise = jnp.clip(noise_std * jax.random.normal(key, action.shape), -noise_clip, noise_clip)
    return jnp.clip(action + noise, -1.0, 1.0)


def exploration_action(action, key, noise_std):
    """A deterministic actor's behaviour action: Gaussian noise, clipped to the bounds."""
    return jnp.clip(action + noise_std * jax.random.normal(key, action.shape), -1.0, 1.0)


def make(algo: str, config, obs_size: int, action_size: int) -> Agent:
    smoothing, delayed = algo == "td3", algo == "td3"
    nets = networks_of(config, obs_size, action_size)

    def init(key, hyper):
        k_policy, k_critic = jax.random.split(key, 4)[:2]  # the trainer takes the other two
        policy, critic = nets.policy_init(k_policy), nets.critic_init(k_critic)
        return dict(policy=policy, policy_opt=adam_init(policy, hyper.lr_actor),
                    target_policy=policy, critic=critic, target_critic=critic,
                    critic_opt=adam_init(critic, hyper.lr_critic))

    def critic_loss(critic, target_critic, target_policy, hyper, batch, key):
        next_action = nets.deterministic(target_policy, batch.next_obs)
        if smoothing:
            next_action = smoothed_target_action(next_action, key, hyper.target_noise,
                                                 hyper.target_noise_clip)
        next_value = jnp.min(nets.critic_apply(target_critic, batch.next_obs, next_action), 0)
        # A termination does not bootstrap; a time-limit truncation does, from the true next_obs.
        target = jax.lax.stop_gradient(hyper.reward_scale * batch.reward
                                       + hyper.gamma * (1.0 - batch.terminated) * next_value)
        q = nets.critic_apply(critic, batch.obs, batch.action)
        return 0.5 * jnp.mean(jnp.sum((q - target) ** 2, axis=0))

    def actor_loss(policy, critic, obs):
        action = nets.deterministic(policy, obs)
        return -jnp.mean(nets.critic_apply_one(first_critic(critic), obs, action))

    def update(state, hyper, batch, key, step):
        k_critic, _ = jax.random.split(key)
        c_loss, c_grads = jax.value_and_grad(critic_loss)(
            state["critic"], state["target_critic"], state["target_policy"], hyper, batch,
            k_critic)
        critic, critic_opt = adam_step(c_grads, state["critic_opt"], state["critic"])
        a_loss, a_grads = jax.value_and_grad(actor_loss)(state["policy"], critic, batch.obs)
        policy, policy_opt = adam_step(a_grads, state["policy_opt"], state["policy"])
        moved = dict(policy=policy, policy_opt=policy_opt,
                     target_critic=target_update(state["target_critic"], critic, hyper.tau),
                     target_policy=target_update(state["target_policy"], policy,
                                                 hyper.tau_actor))
        if delayed:  # the actor and both targets move every policy_delay-th update
            kept = {k: state[k] for k in moved}
            moved = where_tree(every(step, config.policy_delay), moved, kept)
        new = dict(state, critic=critic, critic_opt=critic_opt, **moved)
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss}
        if config.mechanism_metrics:
            metrics.update(critic_grad_norm=global_norm(c_grads),
                           actor_grad_norm=global_norm(a_grads))
        return new, metrics, (
            {"critic": c_loss, "actor": a_loss}, {"critic": c_grads, "actor": a_grads})

    def explore(state, hyper, obs, key):
        return exploration_action(nets.deterministic(state["policy"], obs), key,
                                  hyper.expl_noise)

    def act(state, hyper, obs, key=None):
        return nets.deterministic(state["policy"], obs)

    critics = Critics(
        value=lambda state, obs, action: jnp.min(nets.critic_apply(state["critic"], obs,
                                                                   action), axis=0),
        actor_q=lambda state, obs, action: nets.critic_apply_one(first_critic(state["critic"]),
                                                                 obs, action),
        policy=lambda state, hyper, obs, key: (nets.deterministic(state["policy"], obs),
                                               jnp.zeros(obs.shape[:-1])),
        alpha=lambda state, hyper: jnp.zeros(()))
    return Agent(init=init, update=update, act=act, explore=explore, critics=critics,
                 health=(("critic", "actor"), ("critic", "actor")),
                 diagnostics=lambda state, obs, action: critic_diagnostics(
                     nets, state["critic"], obs, action),
                 saved=lambda state: {k: state[k] for k in ("policy", "target_policy", "critic",
                                                            "target_critic")},
                 extra=dict(networks=nets, critic_loss=critic_loss, actor_loss=actor_loss))
