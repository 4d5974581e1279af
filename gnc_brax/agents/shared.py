"""Fields and pieces the online families share (rejax-style mixins): the critic and policy
networks of Appendix E, the common traced hyperparameters, and the critic diagnostics."""
import dataclasses

import jax.numpy as jnp
from flax import struct

from gnc_brax import gnc
from gnc_brax.agents.base import (DISCOUNT, POSITIVE, POSITIVE_INT, UNIT, hyper, setting)
from gnc_brax.networks import make_networks
from gnc_brax.updates import first_critic


@dataclasses.dataclass(frozen=True)
class NetworkSettings:
    hidden_size: int = setting(256, "units per hidden layer (Table 1: 256)", range=POSITIVE_INT)
    critic_layers: int = setting(3, "hidden layers of the critic (eq. 25: 3)", range=POSITIVE_INT)
    policy_layers: int = setting(2, "hidden layers of the mean and the std networks (App. E: 2)",
                                 range=POSITIVE_INT)
    num_critics: int = setting(2, "critics; the target and the actor use their minimum (td3: "
                                  "the actor uses the first). 1 is the paper's single critic "
                                  "[ddpg: 1]", range=POSITIVE_INT)
    action_cube: bool = setting(None, "critic input [s, a, a^3] (the env decides: off on humanoid "
                                      "as in the paper)")
    q_relu: bool = setting(False, "ReLU on the critic's output as in eq. (25)")
    layer_norm: bool = setting(False, "LayerNorm after each hidden layer of the critic")


@struct.dataclass
class CommonHyper:
    lr_actor: float = hyper(3e-4, "actor learning rate (Table 1: 3e-4)", POSITIVE)
    lr_critic: float = hyper(3e-4, "critic learning rate (Table 1: 3e-4)", POSITIVE)
    tau: float = hyper(0.005, "soft update rate of the target critic τ_c (Table 1: 0.005)", UNIT)
    gamma: float = hyper(0.99, "discount γ (Table 1: 0.99)", DISCOUNT)
    reward_scale: float = hyper(1.0, "multiplies rewards before learning", POSITIVE)


def networks_of(config, obs_size: int, action_size: int, squash: bool = False):
    """The networks of ``config`` (a run config holding ``NetworkSettings``' fields; its
    ``action_cube`` already resolved from the env)."""
    return make_networks(
        obs_size, action_size, hidden_size=config.hidden_size,
        critic_layers=config.critic_layers, policy_layers=config.policy_layers,
        num_critics=config.num_critics, action_cube=config.action_cube, q_relu=config.q_relu,
        layer_norm=config.layer_norm, squash=squash)


def critic_diagnostics(networks, critic_params, obs, action):
    """Mean Q and mean ‖∇_a Q‖ of the first critic on a (normalized) replay batch."""
    q, grad = gnc.action_gradient(networks.critic_apply_one, first_critic(critic_params), obs,
                                  action)
    return {"q_mean": jnp.mean(q), "grad_a_q_norm": jnp.mean(gnc.safe_norm(grad))}


@dataclasses.dataclass(frozen=True)
class OfflineNetworkSettings:
    critic_layers: int = setting(2, "hidden layers of each critic (and of IQL's value net)",
                                 range=POSITIVE_INT)
    policy_layers: int = setting(2, "hidden layers of the policy", range=POSITIVE_INT)
    num_critics: int = setting(2, "critics; targets take their minimum", range=POSITIVE_INT)


@struct.dataclass
class OfflineCommonHyper:
    lr_actor: float = hyper(3e-4, "actor learning rate", POSITIVE)
    lr_critic: float = hyper(3e-4, "critic learning rate", POSITIVE)
    gamma: float = hyper(0.99, "discount γ", DISCOUNT)
    reward_scale: float = hyper(1.0, "multiplies rewards ('auto' for IQL: 1000 / (max - min) "
                                     "episode return)", POSITIVE)
