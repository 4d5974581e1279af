"""Command-line parsing: flags from the config dataclasses, per-env defaults, one-line errors."""
import argparse
import dataclasses
import math
import typing
from datetime import datetime
from typing import List, Optional, Tuple

import numpy as np

from gnc_brax import logs, pbt
from gnc_brax.compile_cache import COMPILE_CACHE_HELP, default_compile_cache
from gnc_brax.records.checkpoint import DEFAULT_INTERVAL_S, Schedule
from gnc_brax.config import (ALGOS, ConfigError, TrainConfig, algo_defaults, check_read,
                             default_hyper, hyper_fields, validate_config, validate_hyper)
from envs.registry import REGISTRY, named
from gnc_brax.brax_names import BRAX_NAMES
from envs import UnknownEnvError, spec_for


class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors as one line and exit code 2 (no usage dump)."""

    def error(self, message):
        raise ConfigError(message)


def parse_int(text: str) -> int:
    """Integers, also written as 1e6 or 1_000_000."""
    try:
        return int(text.replace("_", ""))
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not math.isfinite(value) or value != int(value):
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}")
    return int(value)


def parse_devices(text: str) -> int:
    """A device count, or 'all' (0 here, resolved to the local device count at run time)."""
    if text.strip().lower() == "all":
        return 0
    value = parse_int(text)
    if value <= 0:  # 0 is how "all" is kept: as a count it would silently mean every device
        raise argparse.ArgumentTypeError(f"a device count is positive, or all: got {text!r}")
    return value


def parse_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text!r}")


def _base_type(annotation):
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    return args[0] if args else annotation


def env_default(spec, name: str, training: bool = True):
    """The env's own value of a setting (None: the field's default applies); ``training``:
    its online training defaults count (offline runs take only the env's own facts)."""
    if training and name in spec.train_defaults:
        return spec.train_defaults[name]
    return {"episode_length": spec.episode_length, "action_cube": spec.action_cube}.get(name)


def defaults_text(name: str, default, algos, training: bool = True) -> str:
    """'[default: 2; ddpg: 1; point_mass, point_mass_mjx: 64]': the field's default (or, where
    the env decides, most envs' value), then the algorithms and the envs that change it."""
    per_env = {n: env_default(spec, name, training) for n, spec in REGISTRY.items()}
    if default is None:  # the env's: say the most common value, then the others
        values = [v for v in per_env.values() if v is not None]
        default = max(values, key=values.count) if values else None
    own = [f"{a}: {algo_defaults(a)[name]}" for a in algos if name in algo_defaults(a)]
    by_value = {}  # envs that share a value are named together
    for n, v in per_env.items():
        if v is not None and v != default:
            by_value.setdefault(v, []).append(n)
    own += [f"{', '.join(names)}: {v}" for v, names in by_value.items()]
    return f"[default: {default}" + (f"; {'; '.join(own)}" if own else "") + "]"


def _own_default(help_text: str):
    """A help's own '(default: ...)' words, taken out of it: (the rest, the words or None)."""
    import re
    found = re.search(r" ?\(default: ([^()]*(?:\([^()]*\)[^()]*)*)\)", help_text)
    if not found:
        return help_text, None
    return help_text[:found.start()] + help_text[found.end():], found.group(1)


def brax_spellings(name: str) -> List[str]:
    """Brax's flag for our setting ``name`` where it names that one alone (``--discounting``
    for ``--gamma``); ``--learning_rate``, both learning rates, is ``build_parser``'s."""
    return [f"--{brax}" for brax, ours in BRAX_NAMES.items() if ours == (name,)]


def add_config_flags(parser, config_cls, algos, training: bool = True) -> None:
    """A flag per static field of ``config_cls`` and per traced field of ``algos``' families,
    with the field's help, the algorithms that read it, and its defaults (``training``: the
    envs' online training defaults among them)."""
    everyone = set(algos)
    for f in dataclasses.fields(config_cls):
        if f.name in {a.dest for a in parser._actions}:  # the entry point's own, e.g. --env
            continue
        kind = _base_type(f.type if not isinstance(f.type, str) else eval(f.type, vars(typing)))
        who = f.metadata["readers"]
        words, said = _own_default(f.metadata["help"])
        default = defaults_text(f.name, f.default, algos, training)
        help_text = (words + ("" if set(who) == everyone else f" (read by {', '.join(who)})")
                     + " " + (f"[default: {said}]" if said and "default: None" in default
                              else default))
        kwargs = dict(default=None, help=help_text, dest=f.name)
        flags = [f"--{f.name}", *brax_spellings(f.name)]
        if kind is bool:
            parser.add_argument(*flags, type=parse_bool, metavar="BOOL", **kwargs)
        elif f.name == "devices":
            parser.add_argument(*flags, type=parse_devices, metavar="N|all", **kwargs)
        elif kind is int:
            parser.add_argument(*flags, type=parse_int, metavar="N", **kwargs)
        elif kind is float:
            parser.add_argument(*flags, type=parse_float, metavar="X", **kwargs)
        else:
            parser.add_argument(*flags, choices=f.metadata.get("choices"), **kwargs)
    for name, (f, who) in hyper_fields(algos).items():
        parser.add_argument(f"--{name}", *brax_spellings(name), type=parse_hyper, default=None,
                            metavar="X", dest=name,
                            help=f.metadata["help"] + ("" if set(who) == everyone else
                                                       f" (read by {', '.join(who)})")
                            + " " + defaults_text(name, f.default, who, training))


def parse_hyper(text: str):
    """A traced value: a number ('auto' where an algorithm computes it from its data)."""
    return text if text == "auto" else parse_float(text)


PBT_EVERY = 2  # --pbt_every's default


class BothRates(argparse.Action):
    """``--learning_rate X`` (Brax's one rate): ``--lr_actor X --lr_critic X``; beside either
    of them it is refused, here or in ``checked``, whichever comes last."""

    def __call__(self, parser, namespace, value, option_string=None):
        if namespace.lr_actor is not None or namespace.lr_critic is not None:
            parser.error("--learning_rate sets --lr_actor and --lr_critic both; give it or them")
        namespace.learning_rate = namespace.lr_actor = namespace.lr_critic = value


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="train.py", description="Train GNC (or a baseline) on Brax/MJX environments.",
        allow_abbrev=False)
    add_config_flags(parser, TrainConfig, ALGOS)
    parser.add_argument("--learning_rate", action=BothRates, type=parse_float, default=None,
                        metavar="X", help="Brax's name: sets --lr_actor and --lr_critic to X")
    parser.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2,...",
                        help="sweep a traced hyperparameter that the algorithm reads ("
                             + ", ".join(hyper_fields(ALGOS)) + ") in one compiled program; "
                             "repeat for a grid")
    parser.add_argument("--seeds", type=parse_int, default=None, metavar="N",
                        help="seeds per setting (seed, seed+1, ...), vmapped with the sweep "
                             "[default: 1]")
    parser.add_argument("--runs_per_batch", type=parse_int, default=None, metavar="K",
                        help="split a sweep into sequential batches of K runs "
                             "[default: all at once if memory allows]")
    parser.add_argument("--pbt", action="store_true",
                        help="population-based training of the sweep's members: every "
                             "--pbt_every evaluations the bottom quarter take the learning "
                             "state of members drawn from the top quarter and move each "
                             "swept value by x0.8 or x1.25 (gnc_brax/pbt.py)")
    parser.add_argument("--pbt_every", type=parse_int, default=None, metavar="N",
                        help=f"evaluations between two exploits, with --pbt [default: "
                             f"{PBT_EVERY}]")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue RUN_DIR from its latest checkpoint with its saved "
                             "config; only --num_timesteps may be given beside it (a single "
                             "run's budget raised by an epoch or more; a sweep's is fixed), and "
                             "--env naming the run's own env again (a package.module:function "
                             "of yours is imported only when you name it)")
    parser.add_argument("--checkpoint_every", type=parse_int, default=None, metavar="N",
                        help="write a full checkpoint every N evaluations instead of by wall "
                             "clock [default: off, see --checkpoint_interval]")
    parser.add_argument("--checkpoint_interval", type=parse_float, default=None,
                        metavar="SECONDS",
                        help="write a full checkpoint once this much wall clock (> 0 s) has "
                             "passed since the last one (after every evaluation: "
                             "--checkpoint_every 1); always after the last evaluation and on "
                             "Ctrl-C/SIGTERM; written in the background "
                             f"[default: {DEFAULT_INTERVAL_S:g}]")
    parser.add_argument("--keep_checkpoints", type=parse_int, default=None, metavar="K",
                        help="checkpoints kept on disk (the newest K) [default: 2]")
    parser.add_argument("--out", default=None,
                        help="run folder [default: runs/ENV-ALGO-TIMESTAMP]")
    parser.add_argument("--logger", default=None, metavar="NAMES", help=logs.HELP)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the run in --out, checkpoints included (only a folder "
                             "that one of our runs wrote; anything else is refused)")
    parser.add_argument("--eval", metavar="RUN_DIR",
                        help="evaluate/render/view a finished run instead of training "
                             "(train.py --eval RUN_DIR --help)")
    parser.add_argument("--offline", metavar="DATASET",
                        help="train offline on a D4RL-layout HDF5 file or a Minari folder "
                             "(train.py --offline DATASET --help)")
    parser.add_argument("--list_envs", action="store_true",
                        help="print the available envs and exit")
    launch = parser.add_argument_group(
        "multi-process launch (one command per process; see gnc_brax/distributed.py)")
    launch.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                        help="address of process 0's coordinator [env GNC_COORDINATOR]")
    launch.add_argument("--num_processes", type=parse_int, default=None, metavar="N",
                        help="processes in the run [env GNC_NUM_PROCESSES]")
    launch.add_argument("--process_id", type=parse_int, default=None, metavar="I",
                        help="this process's index, 0 to N-1 [env GNC_PROCESS_ID]")
    parser.add_argument("--compile_cache", default=default_compile_cache(), help=COMPILE_CACHE_HELP)
    parser.argument_default = None
    return parser


def given_flags(args: argparse.Namespace, config_cls, algos) -> dict:
    """The config and hyperparameter flags the user gave (None: not given)."""
    names = [f.name for f in dataclasses.fields(config_cls)] + list(hyper_fields(algos))
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def resolve(args: argparse.Namespace, env=None) -> Tuple[TrainConfig, dict]:
    """Flags over the env's registry defaults over the algorithm's over the fields'; a flag the
    algorithm does not read is refused; then everything is validated. ``env``: the ``EnvSpec``
    of a user's object (``request.from_keywords``'s), else the registry's is read."""
    algo = args.algo or TrainConfig().algo
    if algo not in ALGOS:
        raise ConfigError(f"unknown algo {algo!r}; available: {', '.join(ALGOS)}")
    try:
        spec = spec_for(named(args.env) or TrainConfig().env, env)
    except UnknownEnvError as e:
        raise ConfigError(str(e)) from None
    given = given_flags(args, TrainConfig, ALGOS)
    static = {f.name for f in dataclasses.fields(TrainConfig)}
    readers = {f.name: f.metadata["readers"] for f in dataclasses.fields(TrainConfig)}
    traced = default_hyper(algo)
    # Env defaults only where the algorithm reads them (e.g. a network size).
    env_defaults = {k: v for k, v in spec.train_defaults.items()
                    if algo in readers.get(k, ()) or k in traced}
    for name, value in spec.own.items():  # the env's own config's: the run's, recorded
        if name in given and given[name] != value:
            raise ConfigError(f"--{name} {given[name]} contradicts {spec.name}'s own config "
                              f"({name} {value}): leave it out, or build the env with the one "
                              f"you want")
    merged = {**algo_defaults(algo), **env_defaults, **spec.own, **given}
    check_read(TrainConfig, algo, given, merged)
    config = TrainConfig(**{k: v for k, v in merged.items() if k in static})
    hyper = {**traced, **{k: v for k, v in merged.items() if k in traced}}
    validate_config(config, spec)
    validate_hyper(algo, hyper)
    if getattr(config, "learn_alpha", False) and hyper["alpha"] <= 0:
        raise ConfigError("--learn_alpha needs an initial --alpha > 0")
    return config, hyper


# The checkpoint flags -> the ``checkpoint.Schedule`` fields they set.
SCHEDULE_FLAGS = {"checkpoint_every": "every", "checkpoint_interval": "interval_s",
                  "keep_checkpoints": "keep"}


def checkpoint_schedule(args: argparse.Namespace) -> Schedule:
    """When a run writes its checkpoints, from the flags (defaults in ``Schedule``); checked as
    a resume checks the schedule its config.json records."""
    given = {field: getattr(args, name) for name, field in SCHEDULE_FLAGS.items()}
    return Schedule.checked(**{k: v for k, v in given.items() if v is not None})


def check_compile_cache(folder: str) -> None:
    """--compile_cache: '' (off) or a folder, which may not exist yet, but not a file."""
    import os
    if not folder:
        return
    path = os.path.expanduser(folder)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"--compile_cache {folder}: a file, not a folder ('' turns the cache "
                          f"off)")


def default_out(config: TrainConfig, sweep: bool = False) -> str:
    stamp = datetime.now().strftime('%Y%m%d-%H%M%S')
    env = config.env.replace("/", "_").replace(":", "_")  # dmc/Task, pkg.mod:fn: one folder
    return f"runs/{'sweep-' if sweep else ''}{env}-{config.algo}-{stamp}"


def check_schedule_flags(args: argparse.Namespace) -> None:
    for name, field in SCHEDULE_FLAGS.items():  # the rule a resume reads config.json by
        value = getattr(args, name)
        if value is not None and not Schedule.fits(field, value):
            raise ConfigError(f"--{name} must be {Schedule.RULES[field]}, got {value:g}" + (
                " (a checkpoint after every evaluation: --checkpoint_every 1)"
                if field == "interval_s" and value == 0 else ""))
    if args.checkpoint_every is not None and args.checkpoint_interval is not None:
        raise ConfigError("--checkpoint_every and --checkpoint_interval are two ways to say "
                          "when to write; give one")


def parse(argv: Optional[List[str]] = None):
    """-> (args, config, hyper, sweep axes or None)."""
    from gnc_brax.axes import sweep_pairs  # lazy: pydantic
    args = build_parser().parse_args(argv)
    if args.list_envs:
        given = run_flags(args, besides=())
        if given or args.resume is not None:
            raise ConfigError(f"--list_envs lists the envs and trains nothing; "
                              f"{', '.join('--' + g for g in given or ['resume'])} would "
                              f"change nothing: drop it")
        return args, None, None, None
    check_schedule_flags(args)
    if args.resume is not None:
        # --env names the run's own env again: a factory's code is imported only when named.
        given = run_flags(args, besides=("num_timesteps", "env"))
        named(args.env)
        if given:
            raise ConfigError(f"--resume continues the run as it was configured; "
                              f"{', '.join('--' + g for g in given)} would change it")
        return args, None, None, None
    return (args,) + checked(args, sweep_pairs(args.sweep))


def run_flags(args: argparse.Namespace, besides=()) -> List[str]:
    """The flags given that say how a run trains (its settings, sweep, folder, checkpoints,
    loggers), ``besides`` aside."""
    given = [n for n in given_flags(args, TrainConfig, ALGOS) if n not in besides]
    given += ["sweep"] if args.sweep else []
    given += ["out"] if args.out else []
    given += ["pbt"] if args.pbt else []
    given += [n for n in ("seeds", "runs_per_batch", "pbt_every", *SCHEDULE_FLAGS)
              if getattr(args, n) is not None]
    given += ["overwrite"] if args.overwrite else []
    given += ["logger"] if args.logger is not None else []
    return given


def checked(args: argparse.Namespace, sweep, env=None) -> tuple:
    """A new run's flags, parsed from argv (``parse``) or set from Python values
    (``request.from_keywords``, with ``env`` the ``EnvSpec`` of a user's object), and
    ``sweep``'s (name, values) pairs -> (config, hyper, sweep axes or None), every rule
    checked; ``args``' seeds, logger and pbt_every filled in."""
    from gnc_brax.axes import checked_axes  # lazy: pydantic
    check_schedule_flags(args)
    rate = getattr(args, "learning_rate", None)
    if rate is not None and not args.lr_actor == args.lr_critic == rate:
        raise ConfigError("--learning_rate sets --lr_actor and --lr_critic both; give it or them")
    args.logger = logs.DEFAULT if args.logger is None else logs.parse_loggers(args.logger)
    args.seeds = 1 if args.seeds is None else args.seeds
    config, hyper = resolve(args, env)
    if args.seeds <= 0:
        raise ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
    if config.seed + args.seeds > 2 ** 32:
        raise ConfigError(f"--seed {config.seed} with --seeds {args.seeds} runs past the "
                          f"largest seed, 2^32 - 1")
    if args.runs_per_batch is not None and args.runs_per_batch <= 0:
        raise ConfigError(f"--runs_per_batch must be a positive integer, got {args.runs_per_batch}")
    if args.out is not None and not args.out.strip():
        raise ConfigError("--out '': give a folder, or leave --out out for runs/ENV-ALGO-TIME")
    check_compile_cache(args.compile_cache)
    tiny = [n for n, v in hyper.items() if v != 0 and np.float32(v) == 0]
    if tiny:  # the run computes in float32: such a value would train as 0
        raise ConfigError(f"--{tiny[0]} {hyper[tiny[0]]!r} is 0 in float32, the run's "
                          f"precision; give 0 or a value of at least 1.2e-38")
    axes = checked_axes(sweep, config.algo, settings=dataclasses.asdict(config))
    is_sweep = bool(axes) or args.seeds > 1
    if args.runs_per_batch is not None and not is_sweep:
        raise ConfigError("--runs_per_batch splits a sweep's runs into batches; this is one run")
    runs = int(np.prod([len(v) for _, v in axes])) * args.seeds
    if args.runs_per_batch is not None and args.runs_per_batch > runs:
        raise ConfigError(f"--runs_per_batch {args.runs_per_batch} is more than the sweep's "
                          f"{runs} runs, which train at once without it: it would change "
                          f"nothing; drop it")
    if is_sweep and config.devices != 1:
        raise ConfigError("a sweep spreads its runs over the local devices by itself; "
                          "--devices is for single runs")
    if args.pbt_every is not None and not args.pbt:
        raise ConfigError("--pbt_every sets --pbt's exploits; without --pbt it would change "
                          "nothing")
    if args.pbt:
        args.pbt_every = PBT_EVERY if args.pbt_every is None else args.pbt_every
        pbt.check(args.pbt_every, axes, runs, config.num_evals, args.runs_per_batch,
                  config.algo, dataclasses.asdict(config))
    return config, hyper, (axes if is_sweep else None)
