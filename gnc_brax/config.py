"""Run configuration: ``TrainConfig`` shapes the compiled program, ``Hyper`` only flows through it.

Everything in ``Hyper`` is a traced array inside the jitted loop, so a new β (or a sweep of them)
reuses the compiled program. Everything in ``TrainConfig`` is static: changing it recompiles.
The field docs are the ``--help`` of ``train.py``.
"""
import dataclasses
import math
from dataclasses import field
from typing import Optional

import jax.numpy as jnp
from flax import struct

ALGOS = ("gnc", "gnc-vp", "gnc-pr", "sac", "td3", "ddpg")
DETERMINISTIC_ALGOS = ("td3", "ddpg")
# Per-algorithm defaults, under the env's and the command line's. Table 1 lists τ_a = 1 for
# every algorithm; the SAC family has no target actor, and TD3/DDPG keep their papers' 0.005
# (on point_mass, CPU, 2 seeds, 20k steps: td3 60 vs 24 with τ_a = 1, ddpg 35 vs 17).
ALGO_DEFAULTS = {"ddpg": {"num_critics": 1, "tau_actor": 0.005}, "td3": {"tau_actor": 0.005}}


class ConfigError(ValueError):
    """Bad user input: reported in one line, exit code 2."""


def _f(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    env: str = _f("humanoid", "environment name (see --list_envs)")
    algo: str = _f("gnc", "gnc (value penalty + policy regularization), gnc-vp (penalty only), "
                          "gnc-pr (regularization only), sac (the same base, no GNC terms), "
                          "td3, ddpg (deterministic actors)", choices=ALGOS)
    num_envs: int = _f(1024, "parallel training envs")
    num_timesteps: int = _f(5_000_000, "total env steps (all envs together, prefill included)")
    batch_size: int = _f(256, "transitions per gradient update (Table 1: 256)")
    grad_updates_per_step: int = _f(8, "gradient updates per vectorized env step; "
                                       "updates per transition = this / num_envs")
    num_evals: int = _f(20, "evaluations over the run; training runs in that many epochs")
    num_eval_envs: int = _f(128, "parallel deterministic evaluation episodes")
    episode_length: Optional[int] = _f(None, "time limit per episode (default: the env's)")
    buffer_size: int = _f(1_000_000, "replay capacity in transitions (Table 1: 1e6); "
                                     "rounded down to a multiple of num_envs")
    learning_starts: int = _f(8192, "random-action transitions collected before learning")
    hidden_size: int = _f(256, "units per hidden layer (Table 1: 256)")
    critic_layers: int = _f(3, "hidden layers of the critic (eq. 25: 3)")
    policy_layers: int = _f(2, "hidden layers of the mean and the std networks (App. E: 2)")
    num_critics: int = _f(2, "critics; the target and the actor use their minimum (td3: the "
                             "actor uses the first). 1 is the paper's single critic "
                             "[ddpg: 1]")
    action_cube: Optional[bool] = _f(None, "critic input [s, a, a^3] (default: the env's; "
                                           "off on humanoid as in the paper)")
    q_relu: bool = _f(False, "ReLU on the critic's output as in eq. (25)")
    layer_norm: bool = _f(False, "LayerNorm after each hidden layer of the critic")
    policy: str = _f("tanh", "paper: Gaussian with tanh mean and softplus std, the sample "
                              "clipped to the action bounds; tanh: SAC's tanh-squashed Gaussian",
                     choices=("paper", "tanh"))
    pr_gradient: str = _f("exact", "gradient of the policy regularization: exact (JAX's "
                                   "gradient of eq. 14, the full Hessian-vector product) or "
                                   "diag (eq. 15 as printed: Hessian diagonal only)",
                          choices=("exact", "diag"))
    normalize_obs: bool = _f(True, "normalize observations by running statistics")
    learn_alpha: bool = _f(False, "learn the temperature (SAC's automatic entropy tuning) "
                                  "instead of the paper's fixed alpha")
    policy_delay: int = _f(2, "td3: actor and target updates every this many critic updates")
    on_nonfinite: str = _f("stop", "a NaN/inf loss, gradient or parameter: stop (with the env "
                                   "step, the quantity and the last good checkpoint) or skip "
                                   "such updates and count them", choices=("stop", "skip"))
    steps_per_epoch: Optional[int] = _f(None, "vectorized env steps per epoch (default: from "
                                              "num_timesteps and num_evals; fixed on --resume)")
    devices: int = _f(1, "devices to spread the envs and the replay buffer over, data parallel "
                         "(all: every local device, or every device of a multi-process run); "
                         "--num_envs and --batch_size stay global")
    replay_shards: Optional[int] = _f(None, "replay rings, each fed by its block of envs and "
                                            "sampled for its share of the batch (default: one "
                                            "per device); a 1-device run with the shards of an "
                                            "N-device run draws the same batches")
    seed: int = _f(0, "random seed")

    @property
    def use_value_penalty(self) -> bool:
        return self.algo in ("gnc", "gnc-vp")

    @property
    def use_policy_regularization(self) -> bool:
        return self.algo in ("gnc", "gnc-pr")

    @property
    def deterministic(self) -> bool:
        return self.algo in DETERMINISTIC_ALGOS


@struct.dataclass
class Hyper:
    """Traced hyperparameters (scalars, or a leading run axis in a sweep)."""
    beta: jnp.ndarray
    alpha: jnp.ndarray
    lr_actor: jnp.ndarray
    lr_critic: jnp.ndarray
    lr_alpha: jnp.ndarray
    tau: jnp.ndarray
    gamma: jnp.ndarray
    reward_scale: jnp.ndarray
    tau_actor: jnp.ndarray
    expl_noise: jnp.ndarray
    target_noise: jnp.ndarray
    target_noise_clip: jnp.ndarray


HYPER_DEFAULTS = dict(beta=0.05, alpha=0.1, lr_actor=3e-4, lr_critic=3e-4, lr_alpha=3e-4,
                      tau=0.005, gamma=0.99, reward_scale=1.0, tau_actor=1.0, expl_noise=0.2,
                      target_noise=0.2, target_noise_clip=0.5)
HYPER_HELP = dict(
    beta="GNC weight β of eqs. (12) and (14) (Table 1: 0.05)",
    alpha="temperature α, fixed unless --learn_alpha (Table 1: 0.1); the initial value if learned",
    lr_actor="actor learning rate (Table 1: 3e-4)",
    lr_critic="critic learning rate (Table 1: 3e-4)",
    lr_alpha="temperature learning rate with --learn_alpha",
    tau="soft update rate of the target critic τ_c (Table 1: 0.005)",
    gamma="discount γ (Table 1: 0.99)",
    reward_scale="multiplies rewards before learning",
    tau_actor="td3/ddpg: soft update rate of the target actor τ_a (Table 1: 1, an immediate copy)",
    expl_noise="td3/ddpg: std of the Gaussian exploration noise (Table 1's 'var 0.2', read as "
               "the noise scale as in TD3's code)",
    target_noise="td3: std of the target policy smoothing noise (TD3: 0.2)",
    target_noise_clip="td3: clip of the target policy smoothing noise (TD3: 0.5)",
)


def make_hyper(**values) -> Hyper:
    merged = {**HYPER_DEFAULTS, **values}
    return Hyper(**{k: jnp.asarray(merged[k], jnp.float32) for k in HYPER_DEFAULTS})


def validate_hyper(values: dict) -> None:
    for name, value in values.items():
        if name not in HYPER_DEFAULTS:
            raise ConfigError(f"unknown hyperparameter {name!r}")
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ConfigError(f"--{name} must be a finite number, got {value!r}")
    v = {**HYPER_DEFAULTS, **values}
    if v["beta"] < 0:
        raise ConfigError(f"--beta must be >= 0, got {v['beta']}")
    if v["alpha"] < 0:
        raise ConfigError(f"--alpha must be >= 0, got {v['alpha']}")
    for name in ("expl_noise", "target_noise", "target_noise_clip"):
        if v[name] < 0:
            raise ConfigError(f"--{name} must be >= 0, got {v[name]}")
    if not 0 < v["tau_actor"] <= 1:
        raise ConfigError(f"--tau_actor must be in (0, 1], got {v['tau_actor']}")
    for name in ("lr_actor", "lr_critic", "lr_alpha", "reward_scale"):
        if v[name] <= 0:
            raise ConfigError(f"--{name} must be > 0, got {v[name]}")
    if not 0 < v["tau"] <= 1:
        raise ConfigError(f"--tau must be in (0, 1], got {v['tau']}")
    if not 0 <= v["gamma"] < 1:
        raise ConfigError(f"--gamma must be in [0, 1), got {v['gamma']}")


POSITIVE_INTS = ("num_envs", "num_timesteps", "batch_size", "grad_updates_per_step", "num_evals",
                 "num_eval_envs", "buffer_size", "hidden_size", "critic_layers",
                 "policy_layers", "num_critics", "policy_delay")


def validate_config(config: TrainConfig) -> None:
    from envs import get_spec, UnknownEnvError
    try:
        get_spec(config.env)
    except UnknownEnvError as e:
        raise ConfigError(str(e)) from None
    if config.algo not in ALGOS:
        raise ConfigError(f"unknown algo {config.algo!r}; available: {', '.join(ALGOS)}")
    for name in POSITIVE_INTS:
        value = getattr(config, name)
        if not isinstance(value, int) or value <= 0:
            raise ConfigError(f"--{name} must be a positive integer, got {value!r}")
    if config.episode_length is not None and config.episode_length <= 0:
        raise ConfigError(f"--episode_length must be positive, got {config.episode_length}")
    if config.devices < 0:
        raise ConfigError(f"--devices must be a positive integer or 'all', got {config.devices}")
    for name in ("num_envs", "batch_size"):  # both are split evenly over the devices
        if config.devices > 1 and getattr(config, name) % config.devices:
            raise ConfigError(f"--{name} {getattr(config, name)} is not divisible by --devices "
                              f"{config.devices}")
        if config.replay_shards is not None and getattr(config, name) % config.replay_shards:
            raise ConfigError(f"--{name} {getattr(config, name)} is not divisible by "
                              f"--replay_shards {config.replay_shards}")
    if config.replay_shards is not None and config.replay_shards <= 0:
        raise ConfigError(f"--replay_shards must be a positive integer, got {config.replay_shards}")
    if config.replay_shards is not None and config.devices not in (0, 1) and (
            config.replay_shards % config.devices):
        raise ConfigError(f"--replay_shards {config.replay_shards} is not a multiple of "
                          f"--devices {config.devices}")
    if config.steps_per_epoch is not None and config.steps_per_epoch <= 0:
        raise ConfigError(f"--steps_per_epoch must be positive, got {config.steps_per_epoch}")
    if config.learning_starts < 0:
        raise ConfigError(f"--learning_starts must be >= 0, got {config.learning_starts}")
    if config.learn_alpha and config.deterministic:
        raise ConfigError(f"--learn_alpha has no temperature to learn in {config.algo}")
    if config.buffer_size < config.num_envs:
        raise ConfigError(f"--buffer_size {config.buffer_size} is smaller than --num_envs "
                          f"{config.num_envs}")
    schedule(config)  # raises if the budget is too small


@dataclasses.dataclass(frozen=True)
class Schedule:
    prefill_steps: int  # vectorized env steps of random actions before learning
    steps_per_epoch: int  # vectorized env steps per epoch (one epoch per evaluation)
    buffer_capacity: int  # transitions, a multiple of num_envs

    def env_steps_after(self, config: TrainConfig, epochs: int) -> int:
        return config.num_envs * (self.prefill_steps + epochs * self.steps_per_epoch)


def schedule(config: TrainConfig) -> Schedule:
    n = config.num_envs
    prefill = max(-(-config.learning_starts // n), -(-config.batch_size // n))
    remaining = config.num_timesteps - prefill * n
    steps_per_epoch = config.steps_per_epoch or remaining // (n * config.num_evals)
    if steps_per_epoch < 1:
        need = (prefill + config.num_evals) * n
        raise ConfigError(f"--num_timesteps {config.num_timesteps} is too small for "
                          f"{config.num_evals} evaluations with {n} envs; it needs at least "
                          f"{need}")
    capacity = (config.buffer_size // n) * n
    if capacity < prefill * n:
        raise ConfigError(f"--buffer_size {config.buffer_size} is smaller than the "
                          f"{prefill * n} prefill transitions")
    return Schedule(prefill, steps_per_epoch, capacity)


def resolve_episode_length(config: TrainConfig) -> int:
    from envs import get_spec
    return config.episode_length or get_spec(config.env).episode_length


def resolve_action_cube(config: TrainConfig) -> bool:
    from envs import get_spec
    return get_spec(config.env).action_cube if config.action_cube is None else config.action_cube
