"""A run's request, typed: what ``gnc_brax.train`` and ``gnc_brax.sweep`` ask for, built from
their keywords' Python values, never from a command line made of them.

``from_keywords`` checks each value by the kind of the ``train.py`` flag it stands for (the
parser's own actions say which: a bool is ``True`` or ``False``, not ``"yes"``; an integer may
be written ``1e6`` but not ``"8"``), sets it where the parser would, and then runs the rules
``cli.parse`` runs after argparse (``cli.checked``): one set of rules for both entry points.
"""
import dataclasses
import math
import numbers
from typing import Any, Optional, Tuple

from gnc_brax.brax_names import BRAX_NAMES, playground_keys  # noqa: F401 (api's, and its own)
from gnc_brax.errors import ConfigError
from envs import registry

# Set by the entry point itself, not by a keyword of the run's settings.
NOT_SETTINGS = ("env", "sweep", "resume", "out", "overwrite", "eval", "offline", "list_envs",
                "pbt", "help")


@dataclasses.dataclass(frozen=True)
class RunRequest:
    """A new run or sweep, every value checked: what the run kinds are given."""
    env: Any  # the env's EnvSpec (named config.env): the registry's, or a user object's
    config: Any  # TrainConfig
    hyper: dict  # every traced value of the run (a sweep's: those it does not sweep)
    axes: Optional[list]  # a sweep's (name, values); None: one run
    seeds: int
    runs_per_batch: Optional[int]
    pbt_every: Optional[int]  # None: no PBT
    checkpoints: Any  # checkpoint.Schedule
    loggers: Tuple[str, ...]


def is_bool(value) -> bool:
    return isinstance(value, bool) or type(value).__name__ == "bool_"  # numpy's too


def is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not is_bool(value)


def typed(action, name: str, value):
    """``value`` as the flag ``action`` would hold it, or a refusal naming ``name``."""
    from gnc_brax import cli  # lazy: jax (gnc_brax.api imports this module, and stays light)
    kind = action.type
    if kind is cli.parse_bool:
        if is_bool(value):
            return bool(value)
        want = "True or False"
    elif kind in (cli.parse_int, cli.parse_devices):
        if kind is cli.parse_devices and value == "all":
            return 0
        if is_number(value) and math.isfinite(value) and float(value).is_integer():
            if kind is cli.parse_devices and value <= 0:
                raise ConfigError(f"{name}: a device count is positive, or 'all': got {value!r}")
            return int(value)
        want = "a positive integer or 'all'" if kind is cli.parse_devices else "an integer"
    elif kind in (cli.parse_float, cli.parse_hyper):
        if is_number(value) or (kind is cli.parse_hyper and value == "auto"):
            return value if value == "auto" else float(value)
        want = "a number" + (" or 'auto'" if kind is cli.parse_hyper else "")
    elif action.choices:
        if value in action.choices:
            return value
        choices = ", ".join(repr(c) for c in action.choices)
        raise ConfigError(f"{name}: invalid choice: {value!r} (choose from {choices})")
    elif isinstance(value, str):
        return value
    elif isinstance(value, (list, tuple)) and name == "logger" and all(
            isinstance(v, str) for v in value):
        return ",".join(value)  # parse_loggers reads the names as --logger's text
    else:
        want = "a string"
    raise ConfigError(f"{name} must be {want}, got {value!r}")


def from_keywords(env, values: dict, *, swept: dict = None, pbt=False) -> RunRequest:
    """``env`` (a name, or the ``EnvSpec`` of a user's object: ``registry.user_spec``),
    ``values`` (keywords: ours or Brax's names, None for not given) and a sweep's ``swept``
    lists -> the request; ``pbt``: False, True or the evaluations between exploits."""
    from gnc_brax import cli  # lazy: jax
    parser = cli.build_parser()
    args = parser.parse_args([])
    actions = {a.dest: a for a in parser._actions}
    for given, value in playground_keys(values).items():
        if value is None:
            continue
        for name in BRAX_NAMES.get(given, (given,)):
            if name not in actions or name in NOT_SETTINGS:
                raise ConfigError(f"unknown keyword {given}")
            setattr(args, name, typed(actions[name], given, value))
    user = env if isinstance(env, registry.EnvSpec) else None
    args.env = env.name if user else env
    if not (pbt is False or pbt is True or (isinstance(pbt, numbers.Integral) and pbt >= 1)):
        raise ConfigError(f"pbt must be True, False or a positive integer (evaluations between "
                          f"exploits), got {pbt!r}")
    args.pbt = pbt is not False
    if args.pbt and pbt is not True:
        args.pbt_every = int(pbt)
    sweep = [(name, list(v)) for name, v in (swept or {}).items()]
    config, hyper, axes = cli.checked(args, sweep, env=user)
    return RunRequest(registry.spec_for(config.env, user), config, hyper, axes, args.seeds,
                      args.runs_per_batch, args.pbt_every, cli.checkpoint_schedule(args),
                      tuple(args.logger))
