"""Offline run configuration: ``OfflineConfig`` shapes the program, ``OfflineHyper`` flows
through it as traced arrays (so seeds and β, ξ, α, ... vmap as one program, like online sweeps).

Each algorithm has its own defaults, from its paper; a flag that an algorithm does not read is
refused rather than silently ignored.
"""
import dataclasses
import math
from typing import Dict, Optional

import jax.numpy as jnp
from flax import struct

from gnc_brax.config import ConfigError

ALGOS = ("gnc-bc", "td3-bc", "iql", "bcq")


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
    algo: str
    env: str
    num_updates: int = 1_000_000
    eval_every: int = 5000
    batch_size: int = 256
    num_eval_envs: int = 10  # App. G: 10 evaluation episodes
    episode_length: Optional[int] = None  # default: the env's
    hidden_size: int = 256
    critic_layers: int = 2
    policy_layers: int = 2
    num_critics: int = 2
    action_cube: bool = False  # critic input [s, a, a^3]
    normalize_obs: bool = False  # by the dataset's mean and std (TD3+BC)
    policy_freq: int = 1  # critic updates per actor update (TD3's policy delay)
    pr_gradient: str = "exact"  # gradient of eq. (14)'s regularizer, as gnc_brax.gnc
    vae_hidden_size: int = 750  # BCQ's VAE
    num_samples: int = 10  # BCQ's n sampled actions
    seed: int = 0

    @property
    def num_epochs(self) -> int:
        return self.num_updates // self.eval_every


@struct.dataclass
class OfflineHyper:
    """Traced hyperparameters (scalars, or a leading run axis in a sweep). Unused ones of an
    algorithm keep a placeholder value."""
    beta: jnp.ndarray
    xi: jnp.ndarray
    alpha: jnp.ndarray
    lr_actor: jnp.ndarray
    lr_critic: jnp.ndarray
    lr_value: jnp.ndarray
    lr_vae: jnp.ndarray
    tau: jnp.ndarray
    target_period: jnp.ndarray
    gamma: jnp.ndarray
    policy_noise: jnp.ndarray
    noise_clip: jnp.ndarray
    expectile: jnp.ndarray
    temperature: jnp.ndarray
    phi: jnp.ndarray
    lmbda: jnp.ndarray
    reward_scale: jnp.ndarray


HYPER_NAMES = tuple(f.name for f in dataclasses.fields(OfflineHyper))
AUTO = "auto"  # IQL's reward scale: 1000 / (max - min episode return) of the dataset

_COMMON = dict(lr_actor=3e-4, lr_critic=3e-4, gamma=0.99, reward_scale=1.0)
HYPER_DEFAULTS: Dict[str, Dict[str, object]] = {
    # Sec. 4.4 and App. G; ξ after TD3+BC's α. a' = π_θ'(s') exactly as eq. (12): no smoothing.
    "gnc-bc": dict(_COMMON, beta=0.05, xi=2.5, tau=1.0, target_period=100, policy_noise=0.0,
                   noise_clip=0.5),
    # Fujimoto & Gu 2021.
    "td3-bc": dict(_COMMON, alpha=2.5, tau=0.005, target_period=1, policy_noise=0.2,
                   noise_clip=0.5),
    # Kostrikov et al. 2021 (MuJoCo settings, rewards scaled to a 1000 return range).
    "iql": dict(_COMMON, lr_value=3e-4, tau=0.005, target_period=1, expectile=0.7,
                temperature=3.0, reward_scale=AUTO),
    # Fujimoto et al. 2019.
    "bcq": dict(_COMMON, lr_actor=1e-3, lr_critic=1e-3, lr_vae=1e-3, tau=0.005,
                target_period=1, phi=0.05, lmbda=0.75),
}
STATIC_DEFAULTS: Dict[str, Dict[str, object]] = {
    # App. E's critic: 3 hidden layers on [s, a, a^3] (None: the env's, as online).
    "gnc-bc": dict(critic_layers=3, action_cube=None, normalize_obs=True, policy_freq=1,
                   pr_gradient="exact"),
    "td3-bc": dict(normalize_obs=True, policy_freq=2),
    "iql": dict(),
    # BCQ's critic and perturbation nets are 400-300, its VAE 750-750.
    "bcq": dict(batch_size=100, hidden_size=400, vae_hidden_size=750, num_samples=10),
}
# Static fields every algorithm reads; the rest are per algorithm (STATIC_DEFAULTS).
COMMON_STATIC = ("num_updates", "eval_every", "batch_size", "num_eval_envs", "episode_length",
                 "hidden_size", "seed")
ALGO_STATIC = {"gnc-bc": ("critic_layers", "policy_layers", "num_critics"),
               "td3-bc": ("critic_layers", "policy_layers", "num_critics", "action_cube"),
               "iql": ("critic_layers", "policy_layers", "num_critics", "normalize_obs"),
               "bcq": ("normalize_obs",)}

HYPER_HELP = dict(
    beta="GNC weight β of eqs. (12) and (16)",
    xi="ξ of eq. (17): λ = ξ / mean|Q|",
    alpha="TD3+BC's α: λ = α / mean|Q|",
    lr_actor="actor learning rate",
    lr_critic="critic learning rate",
    lr_value="IQL's value-network learning rate",
    lr_vae="BCQ's VAE learning rate",
    tau="target update rate (1: copy)",
    target_period="updates between target updates (App. G: hard copies every 100)",
    gamma="discount γ",
    policy_noise="std of TD3's target policy smoothing noise",
    noise_clip="clip of the target policy smoothing noise",
    expectile="IQL's expectile τ",
    temperature="IQL's inverse temperature β of the advantage weights",
    phi="BCQ's perturbation range Φ",
    lmbda="BCQ's soft clipped double-Q weight λ",
    reward_scale="multiplies rewards ('auto' for IQL: 1000 / (max - min) episode return)",
)


def algo_flags(algo: str) -> set:
    return (set(COMMON_STATIC) | set(ALGO_STATIC[algo]) | set(STATIC_DEFAULTS[algo])
            | set(HYPER_DEFAULTS[algo]))


def check_algo(algo: str) -> None:
    if algo not in ALGOS:
        raise ConfigError(f"unknown offline algo {algo!r}; available: {', '.join(ALGOS)}")


def check_flags_used(algo: str, names) -> None:
    unused = sorted(set(names) - algo_flags(algo))
    if unused:
        raise ConfigError(f"--{unused[0]} is not a setting of {algo}; its settings: "
                          f"{', '.join(sorted(algo_flags(algo)))}")


def validate_hyper(values: Dict[str, float]) -> None:
    for name, value in values.items():
        if name not in HYPER_NAMES:
            raise ConfigError(f"unknown hyperparameter {name!r}")
        if (not isinstance(value, (int, float)) or isinstance(value, bool)
                or not math.isfinite(value)):
            raise ConfigError(f"--{name} must be a finite number, got {value!r}")
        ok, span = _RANGES.get(name, _NON_NEGATIVE)
        if not ok(value):
            raise ConfigError(f"--{name} must be {span}, got {value:g}")


_POSITIVE = (lambda v: v > 0, "> 0")
_NON_NEGATIVE = (lambda v: v >= 0, ">= 0")
_RANGES = {"lr_actor": _POSITIVE, "lr_critic": _POSITIVE, "lr_value": _POSITIVE,
           "lr_vae": _POSITIVE, "reward_scale": _POSITIVE,
           "tau": (lambda v: 0 < v <= 1, "in (0, 1]"),
           "gamma": (lambda v: 0 <= v < 1, "in [0, 1)"),
           "expectile": (lambda v: 0 < v < 1, "in (0, 1)"),
           "lmbda": (lambda v: 0 <= v <= 1, "in [0, 1]"),
           "target_period": (lambda v: v >= 1 and v == int(v), "an integer >= 1")}


def make_hyper(values: Dict[str, float]) -> OfflineHyper:
    """Traced values; the names an algorithm does not use get 0 (never read)."""
    return OfflineHyper(**{k: jnp.asarray(values.get(k, 0.0), jnp.float32) for k in HYPER_NAMES})


def validate_config(config: OfflineConfig) -> None:
    check_algo(config.algo)
    for name in ("num_updates", "eval_every", "batch_size", "num_eval_envs", "hidden_size",
                 "critic_layers", "policy_layers", "num_critics", "policy_freq",
                 "vae_hidden_size", "num_samples"):
        value = getattr(config, name)
        if not isinstance(value, int) or value <= 0:
            raise ConfigError(f"--{name} must be a positive integer, got {value!r}")
    if config.episode_length is not None and config.episode_length <= 0:
        raise ConfigError(f"--episode_length must be positive, got {config.episode_length}")
    if config.num_updates < config.eval_every:
        raise ConfigError(f"--num_updates {config.num_updates} is less than --eval_every "
                          f"{config.eval_every}: no evaluation would run")
    if config.pr_gradient not in ("exact", "diag"):
        raise ConfigError(f"--pr_gradient must be exact or diag, got {config.pr_gradient!r}")
