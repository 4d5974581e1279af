"""Command-line parsing: flags from the config dataclasses, per-env defaults, one-line errors."""
import argparse
import dataclasses
import math
import typing
from datetime import datetime
from typing import List, Optional, Tuple

from gnc_brax.checkpoint import DEFAULT_INTERVAL_S, Schedule
from gnc_brax.config import (HYPER_DEFAULTS, HYPER_HELP, ConfigError, TrainConfig,
                             validate_config, validate_hyper)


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
    return 0 if text.strip().lower() == "all" else parse_int(text)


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


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="train.py", description="Train GNC (or a baseline) on Brax/MJX environments.",
        allow_abbrev=False)
    defaults = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        kind = _base_type(f.type if not isinstance(f.type, str) else eval(f.type, vars(typing)))
        help_text = f.metadata["help"] + f" [default: {getattr(defaults, f.name)}]"
        kwargs = dict(default=None, help=help_text, dest=f.name)
        if kind is bool:
            parser.add_argument(f"--{f.name}", type=parse_bool, metavar="BOOL", **kwargs)
        elif f.name == "devices":
            parser.add_argument(f"--{f.name}", type=parse_devices, metavar="N|all", **kwargs)
        elif kind is int:
            parser.add_argument(f"--{f.name}", type=parse_int, metavar="N", **kwargs)
        else:
            parser.add_argument(f"--{f.name}", choices=f.metadata.get("choices"), **kwargs)
    for name, default in HYPER_DEFAULTS.items():
        parser.add_argument(f"--{name}", type=parse_float, default=None, metavar="X",
                            help=f"{HYPER_HELP[name]} [default: {default}]")
    parser.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2,...",
                        help="sweep a traced hyperparameter (beta, alpha, lr_actor, lr_critic, "
                             "lr_alpha, tau, gamma, reward_scale) in one compiled program; "
                             "repeat for a grid")
    parser.add_argument("--seeds", type=parse_int, default=1, metavar="N",
                        help="seeds per setting (seed, seed+1, ...), vmapped with the sweep")
    parser.add_argument("--runs_per_batch", type=parse_int, default=None, metavar="K",
                        help="split a sweep into sequential batches of K runs "
                             "[default: all at once if memory allows]")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue RUN_DIR from its latest checkpoint with its saved "
                             "config; only --num_timesteps may be given beside it (raised)")
    parser.add_argument("--checkpoint_every", type=parse_int, default=None, metavar="N",
                        help="write a full checkpoint every N evaluations instead of by wall "
                             "clock [default: off, see --checkpoint_interval]")
    parser.add_argument("--checkpoint_interval", type=parse_float, default=None,
                        metavar="SECONDS",
                        help="write a full checkpoint once this much wall clock has passed "
                             "since the last one; always after the last evaluation and on "
                             "Ctrl-C/SIGTERM; written in the background "
                             f"[default: {DEFAULT_INTERVAL_S:g}]")
    parser.add_argument("--keep_checkpoints", type=parse_int, default=None, metavar="K",
                        help="checkpoints kept on disk (the newest K) [default: 2]")
    parser.add_argument("--out", default=None,
                        help="run folder [default: runs/ENV-ALGO-TIMESTAMP]")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace what --out holds")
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
    parser.add_argument("--compile_cache", default="~/.cache/gnc_brax/xla",
                        help="persistent XLA compilation cache folder; '' turns it off")
    parser.argument_default = None
    return parser


def resolve(args: argparse.Namespace) -> Tuple[TrainConfig, dict]:
    """Flags over the env's registry defaults over the global defaults; then validated."""
    from envs import UnknownEnvError, get_spec
    from gnc_brax.config import ALGO_DEFAULTS
    env_name = args.env or TrainConfig().env
    algo_defaults = ALGO_DEFAULTS.get(args.algo or TrainConfig().algo, {})
    try:
        spec = get_spec(env_name)
    except UnknownEnvError as e:
        raise ConfigError(str(e)) from None
    values = {}
    for f in dataclasses.fields(TrainConfig):
        given = getattr(args, f.name)
        if given is not None:
            values[f.name] = given
        elif f.name in spec.train_defaults:
            values[f.name] = spec.train_defaults[f.name]
        elif f.name in algo_defaults:
            values[f.name] = algo_defaults[f.name]
    config = TrainConfig(**values)
    hyper = {name: getattr(args, name) for name in HYPER_DEFAULTS if getattr(args, name) is not None}
    hyper = {**HYPER_DEFAULTS,
             **{k: v for k, v in algo_defaults.items() if k in HYPER_DEFAULTS},
             **{k: v for k, v in spec.train_defaults.items() if k in HYPER_DEFAULTS}, **hyper}
    validate_config(config)
    validate_hyper(hyper)
    if config.learn_alpha and hyper["alpha"] <= 0:
        raise ConfigError("--learn_alpha needs an initial --alpha > 0")
    return config, hyper


def checkpoint_schedule(args: argparse.Namespace) -> Schedule:
    """When a run writes its checkpoints, from the flags (defaults in ``Schedule``)."""
    given = {"every": args.checkpoint_every, "interval_s": args.checkpoint_interval,
             "keep": args.keep_checkpoints}
    return Schedule(**{k: v for k, v in given.items() if v is not None})


def default_out(config: TrainConfig, sweep: bool = False) -> str:
    stamp = datetime.now().strftime('%Y%m%d-%H%M%S')
    return f"runs/{'sweep-' if sweep else ''}{config.env}-{config.algo}-{stamp}"


def parse(argv: Optional[List[str]] = None):
    """-> (args, config, hyper, sweep axes or None)."""
    from gnc_brax.sweep import parse_axes
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_envs:
        return args, None, None, None
    for name in ("checkpoint_every", "keep_checkpoints"):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            raise ConfigError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    if args.checkpoint_interval is not None and not (
            math.isfinite(args.checkpoint_interval) and args.checkpoint_interval >= 0):
        raise ConfigError(f"--checkpoint_interval must be a number of seconds >= 0, got "
                          f"{args.checkpoint_interval}")
    if args.checkpoint_every is not None and args.checkpoint_interval is not None:
        raise ConfigError("--checkpoint_every and --checkpoint_interval are two ways to say "
                          "when to write; give one")
    if args.resume is not None:
        meaning = [f.name for f in dataclasses.fields(TrainConfig)] + list(HYPER_DEFAULTS)
        given = [n for n in meaning if n != "num_timesteps" and getattr(args, n) is not None]
        given += ["sweep"] if args.sweep else []
        given += ["out"] if args.out else []
        given += [n for n in ("checkpoint_every", "checkpoint_interval", "keep_checkpoints")
                  if getattr(args, n) is not None]
        given += ["overwrite"] if args.overwrite else []
        if given:
            raise ConfigError(f"--resume continues the run as it was configured; "
                              f"{', '.join('--' + g for g in given)} would change it")
        return args, None, None, None
    config, hyper = resolve(args)
    if args.seeds <= 0:
        raise ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
    if args.runs_per_batch is not None and args.runs_per_batch <= 0:
        raise ConfigError(f"--runs_per_batch must be a positive integer, got {args.runs_per_batch}")
    axes = parse_axes(args.sweep)
    is_sweep = bool(axes) or args.seeds > 1
    if is_sweep and config.devices != 1:
        raise ConfigError("a sweep spreads its runs over the local devices by itself; "
                          "--devices is for single runs")
    return args, config, hyper, (axes if is_sweep else None)
