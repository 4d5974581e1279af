"""BCQ (Fujimoto, Meger & Precup 2019): a conditional VAE models the dataset's actions; a
perturbation network moves each decoded action by at most Φ; the critics' target takes, over n
decoded-and-perturbed actions at s', the max of ``λ min_i Q'_i + (1 - λ) max_i Q'_i``; acting
picks the best of n such candidates by Q_1. Sizes as the paper's code: critic and perturbation
nets of two layers (hidden_size, 3/4 of it: 400-300), VAE 750-750 with a latent of 2|A|, the
latent clipped to [-0.5, 0.5] when sampled, the encoder's log std to [-4, 15]. The target takes
n = ``num_samples`` (10) candidates; acting takes ``ACT_SAMPLES`` (100), as BCQ's
``select_action`` does.
"""
import dataclasses
import types

import jax
import jax.numpy as jnp
from flax import struct

from gnc_brax.agents.base import CLOSED_UNIT, PERIOD, POSITIVE, POSITIVE_INT, UNIT, Agent
from gnc_brax.agents.base import hyper, setting
from gnc_brax.agents.shared import OfflineCommonHyper
from gnc_brax.networks import MLP
from gnc_brax.updates import adam_init, adam_step, every, first_critic, target_update

ALGOS = ("bcq",)
ONLINE = False


@dataclasses.dataclass(frozen=True)
class Settings:
    vae_hidden_size: int = setting(750, "units of BCQ's VAE layers", range=POSITIVE_INT)
    num_samples: int = setting(10, "BCQ's sampled actions n", range=POSITIVE_INT)


@struct.dataclass
class Hyper(OfflineCommonHyper):
    lr_vae: float = hyper(1e-3, "BCQ's VAE learning rate", POSITIVE)
    tau: float = hyper(0.005, "target update rate (1: copy)", UNIT)
    target_period: float = hyper(1, "updates between target updates", PERIOD)
    phi: float = hyper(0.05, "BCQ's perturbation range Φ")
    lmbda: float = hyper(0.75, "BCQ's soft clipped double-Q weight λ", CLOSED_UNIT)


# Fujimoto et al. 2019; its critic and perturbation nets are 400-300, its VAE 750-750.
DEFAULTS = {"bcq": dict(lr_actor=1e-3, lr_critic=1e-3, batch_size=100, hidden_size=400)}
REQUIRES = {}

LATENT_CLIP = 0.5
LOG_STD_RANGE = (-4.0, 15.0)
NUM_CRITICS = 2
ACT_SAMPLES = 100  # candidates per state when acting (BCQ's code: 100; its target uses 10)


def networks(config, obs_size: int, action_size: int) -> types.SimpleNamespace:
    """BCQ's networks (twin critics, the perturbation, the VAE), what they compute together and
    their init."""
    widths = (config.hidden_size, max(1, 3 * config.hidden_size // 4))
    latent_size = 2 * action_size
    n = config.num_samples
    critic_net = MLP(widths, 1)
    perturb_net = MLP(widths, action_size)
    encoder = MLP((config.vae_hidden_size,) * 2, 2 * latent_size)
    decoder = MLP((config.vae_hidden_size,) * 2, action_size)

    def q_one(params, obs, action):
        return critic_net.apply(params, jnp.concatenate([obs, action], -1))[..., 0]

    def q_all(params, obs, action):  # [critics, B]
        return jax.vmap(q_one, in_axes=(0, None, None))(params, obs, action)

    def perturb(params, obs, action, phi):
        shift = phi * jnp.tanh(perturb_net.apply(params, jnp.concatenate([obs, action], -1)))
        return jnp.clip(action + shift, -1.0, 1.0)

    def decode(vae, obs, key):
        z = jnp.clip(jax.random.normal(key, (obs.shape[0], latent_size)), -LATENT_CLIP,
                     LATENT_CLIP)
        return jnp.tanh(decoder.apply(vae["decoder"], jnp.concatenate([obs, z], -1)))

    def candidates(vae, actor, obs, key, phi, count=n):
        """``count`` perturbed VAE samples per state: (obs repeated, actions), [B·count, ...]."""
        obs = jnp.repeat(obs, count, axis=0)
        return obs, perturb(actor, obs, jax.lax.stop_gradient(decode(vae, obs, key)), phi)

    def init(key, hyper):
        k_critic, k_actor, k_enc, k_dec = jax.random.split(key, 4)
        critic = jax.vmap(lambda k: critic_net.init(k, jnp.zeros((1, obs_size + action_size))))(
            jax.random.split(k_critic, NUM_CRITICS))
        actor = perturb_net.init(k_actor, jnp.zeros((1, obs_size + action_size)))
        vae = dict(encoder=encoder.init(k_enc, jnp.zeros((1, obs_size + action_size))),
                   decoder=decoder.init(k_dec, jnp.zeros((1, obs_size + latent_size))))
        return dict(actor=actor, target_actor=actor, critic=critic, target_critic=critic, vae=vae,
                    actor_opt=adam_init(actor, hyper.lr_actor),
                    critic_opt=adam_init(critic, hyper.lr_critic),
                    vae_opt=adam_init(vae, hyper.lr_vae))

    return types.SimpleNamespace(q_one=q_one, q_all=q_all, perturb=perturb, decode=decode,
                                 candidates=candidates, encoder=encoder, decoder=decoder,
                                 init=init, num_samples=n)


def make(algo: str, config, obs_size: int, action_size: int) -> Agent:
    nets = networks(config, obs_size, action_size)
    q_one, q_all, perturb, decode, candidates = (nets.q_one, nets.q_all, nets.perturb,
                                                 nets.decode, nets.candidates)
    encoder, decoder, init, n = nets.encoder, nets.decoder, nets.init, nets.num_samples

    def vae_loss(vae, batch, key):
        out = encoder.apply(vae["encoder"], jnp.concatenate([batch.obs, batch.action], -1))
        mean, log_std = jnp.split(out, 2, axis=-1)
        std = jnp.exp(jnp.clip(log_std, *LOG_STD_RANGE))
        z = mean + std * jax.random.normal(key, mean.shape)
        recon = jnp.tanh(decoder.apply(vae["decoder"], jnp.concatenate([batch.obs, z], -1)))
        recon_loss = jnp.mean((recon - batch.action) ** 2)
        kl = -0.5 * jnp.mean(1.0 + jnp.log(std ** 2) - mean ** 2 - std ** 2)
        return recon_loss + 0.5 * kl

    def critic_loss(critic, params, hyper, batch, key):
        obs, action = candidates(params["vae"], params["target_actor"], batch.next_obs, key,
                                 hyper.phi)
        q = q_all(params["target_critic"], obs, action)
        q = hyper.lmbda * jnp.min(q, 0) + (1.0 - hyper.lmbda) * jnp.max(q, 0)
        next_value = jnp.max(q.reshape(-1, n), axis=1)
        target = jax.lax.stop_gradient(hyper.reward_scale * batch.reward
                                       + hyper.gamma * (1.0 - batch.terminated) * next_value)
        current = q_all(critic, batch.obs, batch.action)
        return jnp.mean(jnp.sum((current - target) ** 2, axis=0)), jnp.mean(current[0])

    def actor_loss(actor, critic, vae, hyper, batch, key):
        action = perturb(actor, batch.obs, jax.lax.stop_gradient(decode(vae, batch.obs, key)),
                         hyper.phi)
        return -jnp.mean(q_one(first_critic(critic), batch.obs, action))

    def update(params, hyper, batch, key, step):
        k_vae, k_critic, k_actor = jax.random.split(key, 3)
        v_loss, v_grads = jax.value_and_grad(vae_loss)(params["vae"], batch, k_vae)
        vae, vae_opt = adam_step(v_grads, params["vae_opt"], params["vae"])
        params = dict(params, vae=vae, vae_opt=vae_opt)
        (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            params["critic"], params, hyper, batch, k_critic)
        critic, critic_opt = adam_step(c_grads, params["critic_opt"], params["critic"])
        a_loss, a_grads = jax.value_and_grad(actor_loss)(params["actor"], critic, vae, hyper,
                                                         batch, k_actor)
        actor, actor_opt = adam_step(a_grads, params["actor_opt"], params["actor"])
        sync = every(step, hyper.target_period)
        params = dict(params, actor=actor, actor_opt=actor_opt, critic=critic,
                      critic_opt=critic_opt,
                      target_actor=target_update(params["target_actor"], actor, hyper.tau, sync),
                      target_critic=target_update(params["target_critic"], critic, hyper.tau,
                                                  sync))
        return params, dict(critic_loss=c_loss, actor_loss=a_loss, vae_loss=v_loss,
                            q_mean=q_mean), ({"vae": v_loss, "critic": c_loss, "actor": a_loss},
                                             {"vae": v_grads, "critic": c_grads, "actor": a_grads})

    def act(params, hyper, obs, key):
        """The best of ACT_SAMPLES candidates by Q_1."""
        reps, action = candidates(params["vae"], params["actor"], obs, key, hyper.phi,
                                  ACT_SAMPLES)
        q = q_one(first_critic(params["critic"]), reps, action).reshape(-1, ACT_SAMPLES)
        best = jnp.argmax(q, axis=1)
        return jnp.take_along_axis(action.reshape(-1, ACT_SAMPLES, action_size),
                                   best[:, None, None],
                                   axis=1)[:, 0]

    return Agent(init=init, update=update, act=act, health=(("vae", "critic", "actor"),) * 2)
