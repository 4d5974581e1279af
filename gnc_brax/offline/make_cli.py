"""``python -m gnc_brax.datasets make``: its flags, its checks before anything compiles, and the
folder it writes into (made, locked, never a user's file replaced); the datasets themselves come
from ``gnc_brax.offline.collect.make_datasets``.
"""
import argparse
import contextlib
import os
import shlex
from pathlib import Path
from typing import List

from gnc_brax.records import datasets, manifest
from gnc_brax import cli as online_cli
from gnc_brax.cli import OneLineParser, parse_float, parse_int
from gnc_brax.config import ConfigError
from gnc_brax.records.datasets import KINDS
from gnc_brax.offline import collect
from gnc_brax.offline.collect import COLLECT_ENVS, TRAINED_KINDS, policy_words
from envs import get_spec
from envs.registry import named
from gnc_brax.run.runner import MEMORY_FRACTION, device_memory_bytes


def file_stem(env: str) -> str:
    """An env's name in a file name: Playground's ``dmc/CartpoleSwingup`` is
    ``dmc_CartpoleSwingup`` (a slash would make a folder)."""
    return env.replace("/", "_")


def parse_kinds(text: str) -> List[str]:
    kinds = list(KINDS) if text == "all" else [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        raise ConfigError(f"--kind {text!r}: choose from {', '.join(KINDS)} (comma-separated) "
                          f"or all")
    return kinds


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, allow_abbrev=False,
                      description="Make D4RL-layout datasets from our own policies. Every flag "
                                  "of train.py also sets the online run that trains them.")
    p.add_argument("--env", required=True)
    p.add_argument("--kind", required=True, help=f"{', '.join(KINDS)}, comma-separated, or all")
    p.add_argument("--size", type=parse_int, default=1_000_000,
                   help="transitions of each collected dataset (medium-expert: of each half; "
                        "medium-replay: the replay buffer's)")
    p.add_argument("--out", default="datasets", help="folder for the datasets, ENV-KIND.hdf5 "
                                                           "(a / in ENV written _)")
    p.add_argument("--collect_envs", type=parse_int, default=None,
                   help=f"parallel envs that collect [default: {COLLECT_ENVS}, fewer where "
                        f"--size holds fewer whole episodes]")
    p.add_argument("--medium_fraction", type=parse_float, default=None,
                   help="medium (and medium-replay, medium-expert): this far from the random "
                        "to the expert return [default: 1/3]")
    p.add_argument("--format", default="d4rl", choices=("d4rl", "minari"),
                   help="d4rl: one HDF5 file ENV-KIND.hdf5; minari: a Minari dataset folder "
                        "ENV-KIND/ (data/main_data.hdf5, data/metadata.json)")
    p.add_argument("--overwrite", action="store_true")
    return p


RANDOM_READS = ("--seed", "--episode_length", "--compile_cache")  # what a random collection reads


def make_main(argv: List[str], prog: str = "make", print_fn=print) -> int:
    args, rest = build_parser(prog).parse_known_args(argv)
    kinds = parse_kinds(args.kind)
    if args.size <= 0 or (args.collect_envs is not None and args.collect_envs <= 0):
        raise ConfigError("--size and --collect_envs must be positive integers")
    medium_kinds = {"medium", "medium-replay", "medium-expert"} & set(kinds)
    if args.medium_fraction is not None and not medium_kinds:
        raise ConfigError(f"--medium_fraction is read only for the medium kinds, so it would "
                          f"change nothing for --kind {args.kind}")
    args.medium_fraction = 1 / 3 if args.medium_fraction is None else args.medium_fraction
    if not 0 < args.medium_fraction < 1:
        raise ConfigError(f"--medium_fraction must be in (0, 1), got {args.medium_fraction}")
    if any(flag.split("=")[0] in ("--sweep", "--seeds") for flag in rest):
        raise ConfigError("make trains one policy: --sweep and --seeds don't apply")
    unread = [f for f in rest if f.startswith("--") and f.split("=")[0] not in RANDOM_READS]
    if not set(TRAINED_KINDS) & set(kinds) and unread:
        raise ConfigError(f"--kind {args.kind} trains no policy, so the online run's flags "
                          f"({' '.join(unread)}) would change nothing")
    out = Path(args.out)
    stem = file_stem(named(args.env))
    suffix = ".hdf5" if args.format == "d4rl" else ""  # Minari's: a folder per dataset
    paths = {k: out / f"{stem}-{k}{suffix}" for k in kinds}
    existing = [p for p in paths.values() if p.exists()]
    if existing and not args.overwrite:
        raise ConfigError(f"{existing[0]} exists; pass --overwrite to replace it")
    theirs = [p for p in existing if p.name not in (manifest.entries(out) or {})]
    if theirs:  # by record, not by name: a file no make wrote here is never replaced
        raise ConfigError(f"{theirs[0]} exists and gnc_brax did not write it ({out}'s manifest "
                          f"does not name it), so --overwrite leaves it: move it or pick "
                          f"another --out")
    train_argv = rest + ["--env", args.env] + ([] if "--algo" in rest else ["--algo", "sac"])
    _, config, hyper, _ = online_cli.parse(train_argv)
    check_size(args.size, config.env, len(kinds))
    command = f"{prog} {shlex.join(argv)}"
    with claim_out(out, stem):  # made, writable, and ours alone until the files are written
        made = collect.make_datasets(config, hyper, kinds, args.size, args.collect_envs,
                             args.medium_fraction, print_fn, command=command)
        for kind, data in made.items():
            try:
                (datasets.save if args.format == "d4rl" else datasets.save_minari)(
                    paths[kind], data)
            except OSError as e:
                raise ConfigError(f"writing {paths[kind]} failed ({e.strerror or e}); no part "
                                  f"of it was kept") from None
            print_fn(f"wrote {paths[kind]}: {len(data)} transitions, "
                     f"{policy_words(data.metadata)}")
    return 0


ROW_COPIES = 3  # a dataset's rows held at once: the collected ones, the numpy copy, the writer's


def check_size(size: int, env: str, kinds: int) -> None:
    """--size against the memory its rows take, before anything compiles."""
    spec = get_spec(env)
    row = 4 * (2 * spec.obs_size + spec.action_size + 3)  # obs, next_obs, action, r, flags
    need, have = ROW_COPIES * size * row, device_memory_bytes()
    if have is not None and need > MEMORY_FRACTION * have:
        raise ConfigError(f"--size {size} needs about {need / 2**30:.1f} GiB of memory for its "
                          f"rows but {have / 2**30:.1f} GiB are free; give at most --size "
                          f"{int(MEMORY_FRACTION * have // (ROW_COPIES * row))}")


@contextlib.contextmanager
def claim_out(out: Path, env: str):
    """``out`` made as a folder and locked for this env's datasets (two makes into one folder:
    the second is refused in one line), or one line saying why it can't be."""
    import fcntl
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: a file, not a folder")
    lock = out / f".{env}.make.lock"
    if lock.exists() and lock.name not in (manifest.entries(out) or {}):
        raise ConfigError(f"--out {out} holds a {lock.name} that gnc_brax did not write; "
                          f"nothing of yours is replaced: move it or pick another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied")
        manifest.start(out)  # a folder of datasets may hold the user's files too: only the
        manifest.enter(out, lock.name)  # entries are ours
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise ConfigError(f"--out {out}: can't write datasets there "
                          f"({e.strerror or type(e).__name__})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise ConfigError(f"--out {out}: another make is writing {env}'s datasets there; "
                          f"wait for it or pick another --out") from None
    try:
        yield out
    finally:
        lock.unlink(missing_ok=True)  # while still held: no lock is left after a finished make
        os.close(fd)
