"""Networks of Appendix E: a critic on [s, a, a^3] and a Gaussian policy with separate
mean (tanh) and std (softplus) networks fed by the state."""
import dataclasses
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

MIN_STD = 1e-3  # keeps log pi finite when softplus underflows


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return nn.Dense(self.out)(x)


class Policy(nn.Module):
    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs):
        # Pre-tanh output: the paper's mean is tanh(loc); SAC's squashed Gaussian samples
        # around loc and squashes the sample.
        loc = MLP(self.hidden, self.action_size, name="mean")(obs)
        std = nn.softplus(MLP(self.hidden, self.action_size, name="std")(obs)) + MIN_STD
        return loc, std


@dataclasses.dataclass(frozen=True)
class Networks:
    """Pure functions over parameter pytrees. Critic parameters carry a leading critic axis."""
    policy_init: Callable
    policy_apply: Callable  # (params, obs[B, S]) -> (pre-tanh loc[B, A], std[B, A])
    critic_init: Callable  # key -> stacked params of num_critics critics
    critic_apply_one: Callable  # (params of one critic, obs[B, S], action[B, A]) -> q[B]
    action_size: int
    squash: bool  # tanh-squashed sampling (SAC) instead of the paper's clipped Gaussian

    def critic_apply(self, params, obs, action):
        """-> q[num_critics, B]"""
        return jax.vmap(self.critic_apply_one, in_axes=(0, None, None))(params, obs, action)

    def sample(self, params, obs, key):
        """A reparameterized sample and its log-density: (action[B, A], log_prob[B])."""
        loc, std = self.policy_apply(params, obs)
        noise = jax.random.normal(key, loc.shape)
        if self.squash:
            u = loc + std * noise
            action = jnp.tanh(u)
            log_prob = normal_log_prob(noise, std) - jnp.sum(
                2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
        else:
            # The paper's Gaussian; the env's action bounds are [-1, 1], so the sample is clipped
            # there (the critic never sees actions it was not trained on).
            action = jnp.clip(jnp.tanh(loc) + std * noise, -1.0, 1.0)
            log_prob = normal_log_prob(noise, std)
        return action, log_prob

    def deterministic(self, params, obs):
        return jnp.tanh(self.policy_apply(params, obs)[0])


def normal_log_prob(noise, std):
    """log N(x; mean, std) summed over the action, from ``noise = (x - mean) / std``."""
    return jnp.sum(-0.5 * noise ** 2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def critic_features(obs, action, action_cube: bool):
    parts = [obs, action, action ** 3] if action_cube else [obs, action]
    return jnp.concatenate(parts, axis=-1)


def make_networks(obs_size: int, action_size: int, *, hidden_size: int = 256,
                  critic_layers: int = 3, policy_layers: int = 2, num_critics: int = 2,
                  action_cube: bool = True, q_relu: bool = False, layer_norm: bool = False,
                  squash: bool = False) -> Networks:
    policy = Policy((hidden_size,) * policy_layers, action_size)
    critic = MLP((hidden_size,) * critic_layers, 1, layer_norm=layer_norm)
    dummy_obs = jnp.zeros((1, obs_size))
    dummy_features = critic_features(dummy_obs, jnp.zeros((1, action_size)), action_cube)

    def critic_apply_one(params, obs, action):
        q = critic.apply(params, critic_features(obs, action, action_cube))[..., 0]
        return nn.relu(q) if q_relu else q

    def critic_init(key):
        return jax.vmap(lambda k: critic.init(k, dummy_features))(
            jax.random.split(key, num_critics))

    return Networks(policy_init=lambda key: policy.init(key, dummy_obs),
                    policy_apply=policy.apply, critic_init=critic_init,
                    critic_apply_one=critic_apply_one, action_size=action_size, squash=squash)
