"""Offline run configuration, declared as the online one (``gnc_brax.config``): the run's own
fields and every offline family's ``Settings``, composed into one flat ``OfflineConfig``; the
traced hyperparameters are each family's ``Hyper``, so seeds and β, ξ, α, ... vmap as one
program, like online sweeps. Each algorithm has its own defaults, from its paper; a flag that
an algorithm does not read is refused rather than silently ignored.
"""
import dataclasses
from typing import Optional

from gnc_brax import agents
from gnc_brax.agents.base import CLOSED_UNIT, POSITIVE_INT, SEED, setting as _f
from gnc_brax.config import compose, validate_fields
from gnc_brax.errors import ConfigError

ALGOS = agents.OFFLINE_ALGOS
AUTO = "auto"  # IQL's reward scale: 1000 / (max - min episode return) of the dataset


@dataclasses.dataclass(frozen=True)
class OfflineRunFields:
    algo: str = _f("gnc-bc", "gnc-bc, td3-bc, iql or bcq", choices=ALGOS)
    env: str = _f("", "env name [default: the dataset's]")
    num_updates: int = _f(1_000_000, "gradient updates in all (App. G: 1e6), down to a "
                      "multiple of eval_every", range=POSITIVE_INT)
    eval_every: int = _f(5000, "updates between evaluations (App. G: 5000)", range=POSITIVE_INT)
    batch_size: int = _f(256, "transitions per update", range=POSITIVE_INT)
    num_eval_envs: int = _f(10, "parallel deterministic evaluation episodes (App. G: 10)",
                            range=POSITIVE_INT)
    episode_length: Optional[int] = _f(None, "time limit of evaluation episodes (the env's)",
                                       range=POSITIVE_INT)
    hidden_size: int = _f(256, "units per hidden layer", range=POSITIVE_INT)
    normalize_obs: bool = _f(False, "normalize states by the dataset's mean and std")
    on_nonfinite: str = _f("stop", "a NaN/inf loss, gradient or parameter: stop (with the "
                                   "update and the quantity) or skip such updates and count "
                                   "them", choices=("stop", "skip"))
    max_skipped: float = _f(0.1, "with --on_nonfinite skip: the largest fraction of an epoch's "
                                 "updates that may be skipped; more stops the run as a NaN "
                                 "does without skip (exit 3)", range=CLOSED_UNIT)
    seed: int = _f(0, "first random seed", range=SEED)


OfflineConfig = compose("OfflineConfig", OfflineRunFields,
                        [f for f in agents.FAMILIES if not f.ONLINE])
OfflineConfig.__module__ = __name__
OfflineConfig.num_epochs = property(lambda self: self.num_updates // self.eval_every)


def check_algo(algo: str) -> None:
    if algo not in ALGOS:
        raise ConfigError(f"unknown offline algo {algo!r}; available: {', '.join(ALGOS)}")


def validate_config(config) -> None:
    check_algo(config.algo)
    validate_fields(config)
    if config.num_updates < config.eval_every:
        raise ConfigError(f"--num_updates {config.num_updates} is less than --eval_every "
                          f"{config.eval_every}: no evaluation would run")
