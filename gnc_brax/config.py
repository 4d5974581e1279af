"""Run configuration, declared one way: dataclass fields whose metadata holds the help, the range
and the algorithms that read each one.

``TrainConfig`` is static (changing it recompiles): the run's own fields below, and the
``Settings`` fields of every online agent family, composed into one flat dataclass (a run
folder's ``config.json`` stores it flat). The traced hyperparameters are each family's
``Hyper`` (``gnc_brax.agents``): a new β, or a sweep of them, reuses the compiled program.
A field that the chosen algorithm does not read is refused when given (``check_read``).
"""
import dataclasses
import math
from typing import Dict, Iterable, Optional, Tuple

import jax.numpy as jnp

from gnc_brax import agents
from gnc_brax.agents.base import (CLOSED_UNIT, NON_NEGATIVE, POSITIVE_INT, SEED, check_value,
                                  readers, setting)
from gnc_brax.errors import ConfigError  # noqa: F401  (re-exported: the one bad-input error)
from envs import UnknownEnvError, spec_for
from envs.registry import impl_available

ALGOS = agents.ONLINE_ALGOS
IMPLS = ("auto", "jax", "warp")
_f = setting


@dataclasses.dataclass(frozen=True)
class RunFields:
    """What every online run reads, whatever its algorithm."""
    env: str = _f("humanoid", "environment name (see --list_envs)")
    algo: str = _f("gnc", "gnc (value penalty + policy regularization), gnc-vp (penalty only), "
                          "gnc-pr (regularization only), sac (the same base, no GNC terms), "
                          "td3, ddpg (deterministic actors)", choices=ALGOS)
    num_envs: int = _f(1024, "parallel training envs", range=POSITIVE_INT)
    num_timesteps: int = _f(5_000_000, "total env steps (all envs together, prefill included), "
                            "down to whole epochs", range=POSITIVE_INT)
    batch_size: int = _f(256, "transitions per gradient update (Table 1: 256)",
                         range=POSITIVE_INT)
    grad_updates_per_step: int = _f(8, "gradient updates per vectorized env step; updates per "
                                       "transition = this / num_envs", range=POSITIVE_INT)
    num_evals: int = _f(20, "evaluations over the run; training runs in that many epochs",
                        range=POSITIVE_INT)
    num_eval_envs: int = _f(128, "parallel deterministic evaluation episodes",
                            range=POSITIVE_INT)
    episode_length: Optional[int] = _f(None, "time limit per episode (the env's)",
                                       range=POSITIVE_INT)
    buffer_size: int = _f(1_000_000, "replay capacity in transitions (Table 1: 1e6); rounded "
                                     "down to a multiple of num_envs", range=POSITIVE_INT)
    learning_starts: int = _f(8192, "random-action transitions collected before learning",
                              range=NON_NEGATIVE)
    normalize_obs: bool = _f(True, "normalize observations by running statistics")
    mechanism_metrics: bool = _f(False, "measure what GNC changes, every epoch: the critics' "
                                        "overestimation on episodes of their own policy, "
                                        "||grad_a Q|| at the policy's actions, the loss "
                                        "gradients' and GNC terms' sizes, the policy's "
                                        "smoothness and Lipschitz estimate (docs/mechanism.md; "
                                        "off by default: measured at 5 percent of a CPU "
                                        "epoch and 26 percent of an H100 hopper epoch)")
    on_nonfinite: str = _f("stop", "a NaN/inf loss, gradient or parameter: stop (with the env "
                                   "step, the quantity and the last good checkpoint) or skip "
                                   "such updates and count them", choices=("stop", "skip"))
    max_skipped: float = _f(0.1, "with --on_nonfinite skip: the largest fraction of an epoch's "
                                 "updates that may be skipped; more stops the run as a NaN "
                                 "does without skip (exit 3)", range=CLOSED_UNIT)
    steps_per_epoch: Optional[int] = _f(None, "vectorized env steps per epoch (default: from "
                                              "num_timesteps and num_evals; fixed on --resume)",
                                        range=POSITIVE_INT)
    devices: int = _f(1, "devices to spread the envs and the replay buffer over, data parallel "
                         "(all: every local device, or every device of a multi-process run); "
                         "--num_envs and --batch_size stay global", range=NON_NEGATIVE)
    replay_shards: Optional[int] = _f(None, "replay rings, each fed by its block of envs and "
                                            "sampled for its share of the batch (default: one "
                                            "per device); a 1-device run with the shards of an "
                                            "N-device run draws the same batches",
                                      range=POSITIVE_INT)
    impl: str = _f("auto", "MJX's implementation the envs step on: warp (MuJoCo Warp, several "
                           "times faster physics on a GPU), jax, or auto: warp on a GPU where "
                           "warp-lang is installed and the env's physics is MJX's, else jax "
                           "(Warp on a CPU steps slower than JAX); config.json records the one "
                           "used", choices=IMPLS)
    seed: int = _f(0, "random seed", range=SEED)


def compose(name: str, run_fields, families) -> type:
    """One flat frozen dataclass of ``run_fields`` and every family's ``Settings``; each field's
    metadata gets ``readers``, the algorithms that read it (same-named fields merge)."""
    fields: Dict[str, Tuple[dataclasses.Field, set]] = {}
    every_algo = tuple(a for fam in families for a in fam.ALGOS)
    for f in dataclasses.fields(run_fields):
        fields[f.name] = (f, set(every_algo))
    for fam in families:
        for f in dataclasses.fields(fam.Settings):
            first, who = fields.setdefault(f.name, (f, set()))
            who.update(readers(f, fam.ALGOS))
    spec = [(n, f.type, dataclasses.field(default=f.default, metadata={
        **f.metadata, "readers": tuple(a for a in every_algo if a in who)}))
        for n, (f, who) in fields.items()]
    return dataclasses.make_dataclass(name, spec, frozen=True)


TrainConfig = compose("TrainConfig", RunFields, [f for f in agents.FAMILIES if f.ONLINE])
TrainConfig.__doc__ = __doc__.split("\n\n")[1]
TrainConfig.__module__ = __name__


def field_map(cls) -> Dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def hyper_fields(algos: Iterable[str]) -> Dict[str, Tuple[dataclasses.Field, Tuple[str, ...]]]:
    """Every traced field of ``algos``' families: name -> (field, the algorithms reading it)."""
    out: Dict[str, Tuple[dataclasses.Field, list]] = {}
    for algo in algos:
        fam = agents.family(algo)
        for f in dataclasses.fields(fam.Hyper):
            if algo in readers(f, fam.ALGOS):
                out.setdefault(f.name, (f, []))[1].append(algo)
    return {n: (f, tuple(who)) for n, (f, who) in out.items()}


def algo_defaults(algo: str) -> dict:
    return dict(agents.family(algo).DEFAULTS.get(algo, {}))


def default_hyper(algo: str) -> Dict[str, float]:
    """The traced values an ``algo`` run starts from: its fields' defaults, then its own."""
    fam = agents.family(algo)
    own = algo_defaults(algo)
    return {f.name: own.get(f.name, f.default) for f in dataclasses.fields(fam.Hyper)
            if algo in readers(f, fam.ALGOS)}


def make_hyper(algo: str, values: Dict[str, float]):
    """``algo``'s ``Hyper`` as float32 arrays (scalars, or stacked runs); names it does not
    read are refused, the ones it lacks get their defaults."""
    fam = agents.family(algo)
    unknown = set(values) - set(default_hyper(algo))
    if unknown:
        raise ConfigError(f"{algo} has no hyperparameter {sorted(unknown)[0]!r}")
    merged = {f.name: f.default for f in dataclasses.fields(fam.Hyper)}
    merged.update(default_hyper(algo), **values)
    return fam.Hyper(**{k: jnp.asarray(v, jnp.float32) for k, v in merged.items()})


def validate_hyper(algo: str, values: Dict[str, float]) -> None:
    fields = hyper_fields([algo])
    for name, value in values.items():
        if name not in fields:
            raise ConfigError(f"{algo} has no hyperparameter {name!r}")
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ConfigError(f"--{name} must be a finite number, got {value!r}")
        check_value(fields[name][0], value)


# Run fields read only beside another setting's value.
RUN_REQUIRES = {"max_skipped": ("on_nonfinite", "skip")}


def check_read(config_cls, algo: str, given: Iterable[str], settings: dict) -> None:
    """Refuses a given flag (static or traced) that ``algo`` does not read, naming those that
    do; and a traced one read only beside a setting that is off (``REQUIRES``)."""
    static = field_map(config_cls)
    traced = hyper_fields(a for a in static["algo"].metadata["choices"])
    for name in given:
        if name in static:
            who = static[name].metadata["readers"]
        elif name in traced:
            who = traced[name][1]
        else:
            continue
        if algo not in who:
            raise ConfigError(f"--{name} is not read by {algo}, so it would change nothing; "
                              f"it is read by {', '.join(who)}")
        if name in RUN_REQUIRES and settings.get(RUN_REQUIRES[name][0]) != RUN_REQUIRES[name][1]:
            setting_, value = RUN_REQUIRES[name]
            raise ConfigError(f"--{name} is read only with --{setting_} {value}, so it would "
                              f"change nothing here")
        needs = agents.family(algo).REQUIRES.get(name)
        if needs and not settings.get(needs):
            raise ConfigError(f"--{name} is read only with --{needs}, so it would change "
                              f"nothing here")


def validate_fields(config) -> None:
    """Each field within its range and choices."""
    for f in dataclasses.fields(config):
        check_value(f, getattr(config, f.name))


def validate_config(config, spec=None) -> None:
    """``spec``: the run's env where it is the user's object (``envs.spec_for``)."""
    try:
        spec = spec_for(config.env, spec)
    except UnknownEnvError as e:
        raise ConfigError(str(e)) from None
    if config.algo not in ALGOS:
        raise ConfigError(f"unknown algo {config.algo!r}; available: {', '.join(ALGOS)}")
    validate_fields(config)
    for name in ("num_envs", "batch_size"):  # both are split evenly over the devices
        if config.devices > 1 and getattr(config, name) % config.devices:
            raise ConfigError(f"--{name} {getattr(config, name)} is not divisible by --devices "
                              f"{config.devices}")
        if config.replay_shards is not None and getattr(config, name) % config.replay_shards:
            raise ConfigError(f"--{name} {getattr(config, name)} is not divisible by "
                              f"--replay_shards {config.replay_shards}")
    if config.replay_shards is not None and config.devices not in (0, 1) and (
            config.replay_shards % config.devices):
        raise ConfigError(f"--replay_shards {config.replay_shards} is not a multiple of "
                          f"--devices {config.devices}")
    if config.buffer_size < config.num_envs:
        raise ConfigError(f"--buffer_size {config.buffer_size} is smaller than --num_envs "
                          f"{config.num_envs}")
    check_impl(config, spec)
    schedule(config)  # raises if the budget is too small


@dataclasses.dataclass(frozen=True)
class Schedule:
    prefill_steps: int  # vectorized env steps of random actions before learning
    steps_per_epoch: int  # vectorized env steps per epoch (one epoch per evaluation)
    buffer_capacity: int  # transitions, a multiple of num_envs

    def env_steps_after(self, config, epochs: int) -> int:
        return config.num_envs * (self.prefill_steps + epochs * self.steps_per_epoch)

    def total_env_steps(self, config) -> int:
        """What the whole run makes: ``num_timesteps`` down to whole epochs."""
        return self.env_steps_after(config, config.num_evals)


def schedule(config) -> Schedule:
    n = config.num_envs
    prefill = max(-(-config.learning_starts // n), -(-config.batch_size // n))
    remaining = config.num_timesteps - prefill * n
    steps_per_epoch = config.steps_per_epoch or remaining // (n * config.num_evals)
    if steps_per_epoch < 1:
        need = (prefill + config.num_evals) * n
        raise ConfigError(f"--num_timesteps {config.num_timesteps} is too small for "
                          f"{config.num_evals} evaluations with {n} envs; it needs at least "
                          f"{need}: the prefill of {prefill * n} random-action steps first "
                          f"(--learning_starts {config.learning_starts}, at least one batch, "
                          f"in whole steps of the {n} envs), then a step per evaluation")
    capacity = (config.buffer_size // n) * n
    if capacity < prefill * n:
        raise ConfigError(f"--buffer_size {config.buffer_size} is smaller than the "
                          f"{prefill * n} prefill transitions")
    return Schedule(prefill, steps_per_epoch, capacity)


def resolve_impl(config, spec=None) -> str:
    """``--impl`` as it applies here: auto is warp on a GPU for an MJX env of the registry
    where warp-lang is installed, else jax."""
    import jax
    if config.impl != "auto":
        return config.impl
    try:
        mjx = spec_for(config.env, spec).mjx
    except UnknownEnvError:  # an env object that is not in the request: its own physics
        return "jax"
    return "warp" if mjx and jax.default_backend() == "gpu" and impl_available("warp") else "jax"


def check_impl(config, spec=None) -> None:
    """Refuses --impl warp where it can't run or would change nothing, in one line."""
    if config.impl != "warp":
        return
    if not impl_available("warp"):
        raise ConfigError("--impl warp needs warp-lang: pip install -c constraints.txt -e "
                          "'.[warp]'")
    try:
        spec = spec_for(config.env, spec)
    except UnknownEnvError:
        return  # an env object: make_train says whether it can go on Warp
    if not spec.mjx:
        raise ConfigError(f"--impl warp: {config.env} has no MJX physics (its step is closed "
                          f"form), so it would change nothing; point_mass_mjx is point_mass "
                          f"through MJX")
    if config.devices != 1:
        raise ConfigError("--impl warp runs on one device: Warp's step is a custom call that "
                          "XLA does not split over devices; pass --devices 1 or --impl jax")


def resolve_episode_length(config, spec=None) -> int:
    return config.episode_length or spec_for(config.env, spec).episode_length


def resolve_action_cube(config, spec=None) -> bool:
    return (spec_for(config.env, spec).action_cube if config.action_cube is None
            else config.action_cube)
