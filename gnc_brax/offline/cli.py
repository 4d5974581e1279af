"""``python train.py --offline DATASET --algo gnc-bc [...]``: trains on a fixed dataset, evaluates in
the vectorized MJX env every ``--eval_every`` updates, and writes the online runs' folder
(config.json, metrics.jsonl with ``updates`` and ``normalized_score``, params.msgpack,
status.json). Seeds and ``--sweep`` values are one vmapped program sharing the dataset; a sweep
writes each run under ``runs/NAME`` and a summary beside them.

Bad input (a missing or malformed file, a dataset of another env, an unknown algo or flag) is
one line on stderr and exit code 2, before anything is compiled.
"""
import argparse
import dataclasses
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import UnknownEnvError, get_spec, make as make_env
from envs.registry import named
from gnc_brax.records import datasets, checkpoint, runlog
from gnc_brax import logs
from gnc_brax.run.console import Console, watch
from gnc_brax.run.programs import RUN_ONCE, still_compiling
from gnc_brax.compile_cache import COMPILE_CACHE_HELP, default_compile_cache, use_compile_cache
from gnc_brax.run.entry import diverged_exit, run_entry
from gnc_brax.cli import OneLineParser, add_config_flags, given_flags, parse_float, parse_int
from gnc_brax.config import (ConfigError, algo_defaults, check_read, default_hyper, make_hyper,
                             validate_hyper)
from gnc_brax.offline_config import ALGOS, AUTO, OfflineConfig, validate_config
from gnc_brax.records.provenance import device_description, versions
from gnc_brax.run.host_loop import drive
from gnc_brax.run.kind import RunKind
from gnc_brax.summary import summarize
from gnc_brax.axes import expand, parse_axes
from gnc_brax.run.runner import cpu_hint

PROG = "train.py"


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, allow_abbrev=False,
                      description="Offline RL on a D4RL-layout HDF5 file or a Minari folder.")
    p.add_argument("--offline", required=True, metavar="DATASET",
                   help="D4RL-layout .hdf5 file, or a Minari dataset folder")
    p.add_argument("--algo", default="gnc-bc", choices=ALGOS, help="offline algorithm")
    p.add_argument("--env", default=None, help="env name [default: the dataset's]")
    add_config_flags(p, OfflineConfig, ALGOS, training=False)
    p.add_argument("--sweep", action="append", default=[], metavar="NAME=V1,V2,...",
                   help="sweep a traced hyperparameter in one vmapped program; repeat for a grid")
    p.add_argument("--seeds", type=parse_int, default=1, help="seeds per setting, vmapped")
    p.add_argument("--random_return", type=parse_float, default=None,
                   help="reference return of a random policy [default: the dataset's]")
    p.add_argument("--expert_return", type=parse_float, default=None,
                   help="reference return of an expert policy [default: the dataset's]")
    p.add_argument("--out", default=None, help="run folder [default: runs/offline-ENV-ALGO-TIME]")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in --out, checkpoints included (only a folder that "
                        "one of our runs wrote)")
    p.add_argument("--logger", default=None, metavar="NAMES", help=logs.HELP)
    p.add_argument("--compile_cache", default=default_compile_cache(), help=COMPILE_CACHE_HELP)
    return p


def resolve(args, data: datasets.Dataset):
    """-> (OfflineConfig, traced hyperparameter values, sweep axes); everything checked."""
    algo = args.algo
    given = {k: v for k, v in given_flags(args, OfflineConfig, ALGOS).items()
             if k not in ("algo", "env")}
    merged = {**algo_defaults(algo), **given}
    check_read(OfflineConfig, algo, given, merged)
    static = {f.name for f in dataclasses.fields(OfflineConfig)}
    config = OfflineConfig(algo=algo, env=args.env,
                           **{k: v for k, v in merged.items() if k in static})
    validate_config(config)
    hyper = {**default_hyper(algo), **{k: v for k, v in merged.items() if k not in static}}
    if hyper.get("reward_scale") == AUTO:
        hyper["reward_scale"] = iql_reward_scale(data)
    validate_hyper(algo, hyper)
    if args.seeds <= 0:
        raise ConfigError(f"--seeds must be a positive integer, got {args.seeds}")
    return config, hyper, parse_axes(args.sweep, algo, OfflineConfig,
                                      settings=dataclasses.asdict(config))


def iql_reward_scale(data: datasets.Dataset) -> float:
    """IQL's MuJoCo rewards: scaled so that the dataset's episode returns span 1000."""
    returns = datasets.episode_returns(data)
    spread = float(returns.max() - returns.min()) if len(returns) > 1 else 0.0
    return 1000.0 / spread if spread > 0 else 1.0


def load_for_env(path: str, env_name: Optional[str]):
    data = datasets.load(path)
    name = named(env_name) or data.metadata.get("env")
    if not name:
        raise ConfigError(f"dataset {path} does not name its env; pass --env")
    try:
        spec = get_spec(name)
    except UnknownEnvError as e:
        raise ConfigError(f"{e}{'' if env_name else f' (named by dataset {path}; pass --env)'}"
                          ) from None
    datasets.check_env(data, path, spec.obs_size, spec.action_size, name)
    return data, name


def references(args, data: datasets.Dataset):
    """(random, expert) returns of the normalized score: the flags', else the dataset's. A
    flag that is not finite, or references that are equal, are refused (the score would be
    NaN or infinite)."""
    meta = data.metadata
    for name in ("random_return", "expert_return"):
        value = getattr(args, name)
        if value is not None and not np.isfinite(value):
            raise ConfigError(f"--{name} must be a finite number, got {value}")

    def pick(flag, key):
        try:
            value = float(flag if flag is not None else meta.get(key))
        except (TypeError, ValueError):  # absent, or not a number
            return None
        return value if np.isfinite(value) else None

    random_ref, expert_ref = (pick(args.random_return, "ref_random_return"),
                              pick(args.expert_return, "ref_expert_return"))
    if random_ref is not None and random_ref == expert_ref:
        raise ConfigError(f"--expert_return {expert_ref:g} equals the random return: the "
                          f"normalized score would divide by zero")
    return random_ref, expert_ref


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)

    def body():
        args = build_parser().parse_args(argv)
        loggers = logs.DEFAULT if args.logger is None else logs.parse_loggers(args.logger)
        data, env_name = load_for_env(args.offline, args.env)
        args.env = env_name
        config, hyper, axes = resolve(args, data)
        use_compile_cache(args.compile_cache)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = args.out or f"runs/offline-{config.env}-{config.algo}-{stamp}"
        random_ref, expert_ref = references(args, data)
        console = watch(Console())  # train.py's, where it made one
        try:
            return diverged_exit(train_offline(
                config, hyper, axes, args.seeds, data, Path(out), dataset_path=args.offline,
                random_return=random_ref, expert_return=expert_ref, overwrite=args.overwrite,
                print_fn=console, loggers=loggers))
        finally:
            console.close()

    return run_entry(PROG, body)


PROBE_UPDATES = 100
# The probe is a program of its own: its compile (3.4 s for GNC-BC at hidden 64 on a 2-core
# CPU, beside 0.5 s for 1000 of its updates) pays only where the first evaluation is far off.
PROBE_FROM = 2500


class OfflineRuns(RunKind):
    """Runs of (axes x seeds) on one dataset, as one vmapped program sharing it: one run writes
    into its root folder (``lone``), a sweep's into ``runs/NAME``. Its step is an update; where
    the first evaluation is far off (``eval_every`` of PROBE_FROM or more), the rate of
    PROBE_UPDATES updates timed on a copy of the state comes first, with the ETA."""
    step_field = update_field = "updates"
    resume_call = "gnc_brax.sweep"

    def __init__(self, config: OfflineConfig, trainer, device_data, info: dict, axes,
                 batch: int, single: bool, random_return, expert_return):
        self.config, self.trainer, self.data, self.info = config, trainer, device_data, info
        self.axes, self.batch, self.lone = axes, batch, single
        self.random_return, self.expert_return = random_return, expert_return
        self.label = f"{config.algo} on {config.env} (offline)"
        self.num_epochs, self.steps_per_epoch = config.num_epochs, config.eval_every
        self.max_skipped = config.max_skipped if config.on_nonfinite == "skip" else None
        # a jit as an attribute: ``jax.eval_shape(kind.init, ...)`` must see the jit itself
        self.init = jax.jit(jax.vmap(trainer.init), compiler_options=RUN_ONCE)
        self._epoch = jax.jit(jax.vmap(trainer.epoch, in_axes=(0, None)), donate_argnums=0)

    def epoch(self, state):
        return self._epoch(state, self.data)

    def hypers(self, padded):
        return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[
            make_hyper(self.config.algo, r.hyper) for r in padded])

    def saved(self, state):
        shaped = lambda x: jnp.broadcast_to(x, (self.batch,) + x.shape)
        return {"params": state.agent, "obs_mean": shaped(self.data.obs_mean),
                "obs_std": shaped(self.data.obs_std)}

    def describe_nonfinite(self, mask):
        return self.trainer.describe_nonfinite(mask)

    def run_info(self, r):
        return {**self.info, "hyper": r.hyper, "config": {**self.info["config"], "seed": r.seed},
                "sweep_run": {"swept": r.swept, "seed": r.seed}}

    def probe(self, state, print_fn):
        if self.config.eval_every < PROBE_FROM:
            return None
        run = jax.jit(jax.vmap(lambda s: self.trainer.updates(s, self.data, PROBE_UPDATES)))
        with still_compiling(print_fn, "a copy of the updates, to time them"):
            jax.block_until_ready(run(state))  # the first call compiles and sets the program up
        t = time.perf_counter()
        jax.block_until_ready(run(state))
        return PROBE_UPDATES, time.perf_counter() - t

    def record(self, r):
        return {**r, "updates_per_s": r["sps"], "normalized_score": float(
            datasets.normalized_score(r["eval_return"], self.random_return,
                                      self.expert_return))}

    def final(self, r):
        return {"final_eval_return": r.get("eval_return"),
                "final_normalized_score": r.get("normalized_score"), "updates": r.get("updates")}

    def summarize(self, root, runs, print_fn):
        return summarize(root, runs, self.axes, self.label, x_field="updates",
                         scores=("eval_return", "normalized_score"), print_fn=print_fn)


def offline_info(config: OfflineConfig, data: datasets.Dataset, dataset_path: str,
                 random_return: Optional[float], expert_return: Optional[float]) -> dict:
    """What every config.json of an offline run holds: its settings and its dataset's identity."""
    return {"config": dataclasses.asdict(config), "offline": True,
            "dataset": {"path": str(dataset_path), "transitions": len(data),
                        "sha256": datasets.checksum(data),
                        "obs_size": data.obs_size, "action_size": data.action_size,
                        "metadata": data.metadata, "ref_random_return": random_return,
                        "ref_expert_return": expert_return},
            "versions": versions(), "device": device_description(), "command": " ".join(sys.argv)}


def train_offline(config: OfflineConfig, hyper: Dict[str, float], axes, num_seeds: int,
                  data: datasets.Dataset, out: Path, *, dataset_path: str = "",
                  random_return: Optional[float] = None, expert_return: Optional[float] = None,
                  overwrite: bool = False, print_fn: Callable[[str], None] = print,
                  trainer=None, resume: Optional[dict] = None,
                  checkpoints: Optional[checkpoint.Schedule] = None,
                  stop_after_epochs: Optional[int] = None,
                  loggers: Sequence[str] = logs.DEFAULT) -> dict:
    """All runs of (axes × seeds) as one vmapped program sharing the dataset, driven by
    ``host_loop.drive`` (checkpoints, ``resume``: the config.json ``records.resumed`` read,
    signals, non-finite stop, as online);
    returns the run folders, the final state and each run's last metrics."""
    from gnc_brax.offline_loop import make_offline_train, to_device  # lazy: mujoco

    cpu_hint(get_spec(config.env), print_fn)  # its evaluation steps the env, compiled whole
    runs = expand(axes, num_seeds, config.seed, hyper)
    single = len(runs) == 1 and not axes
    trainer = trainer or make_offline_train(config, make_env(config.env), data.obs_size,
                                            data.action_size)
    config = trainer.config  # resolved: episode length, critic input
    device_data = to_device(data, config.normalize_obs)
    info = offline_info(config, data, dataset_path, random_return, expert_return)

    root_info = {**info, "hyper": hyper, **({} if single else {"sweep": {
        "axes": [{"name": n, "values": v} for n, v in axes], "seeds": num_seeds,
        "runs": [r.name for r in runs]}})}
    num_devices = jax.local_device_count()
    batch = len(runs) + (-len(runs) % num_devices)  # equal shards
    kind = OfflineRuns(config, trainer, device_data, info, axes, batch, single, random_return,
                       expert_return)
    made = config.num_epochs * config.eval_every  # whole evaluation periods
    print_fn(f"{config.algo} on {len(data)} transitions of {config.env}: {len(runs)} run"
             f"{'s' if len(runs) > 1 else ''}, {made} updates"
             + ("" if made == config.num_updates else
                f" (--num_updates {config.num_updates} down to whole evaluation periods)")
             + f" of batch "
             f"{config.batch_size}, evaluation every {config.eval_every}; folder {out}")
    if random_return is None or expert_return is None:
        print_fn("no normalized score: the dataset records no random and expert returns "
                 "(--random_return and --expert_return give them)")
    result = drive(kind, runs, Path(out), batch, root_info=root_info, checkpoints=checkpoints,
                   resume=resume, overwrite=overwrite, stop_after=stop_after_epochs,
                   print_fn=print_fn, loggers=loggers)
    root = Path(result["root"])
    run_dirs = [root] if single else [root / "runs" / r.name for r in runs]
    last = [(runlog.read_metrics(d) or [{}])[-1] for d in run_dirs]
    return {**result, "run_dirs": [str(d) for d in run_dirs], "last": last,
            "trainer": trainer}


def resume_offline(r, print_fn=print) -> dict:
    """``train.py --resume RUN_DIR`` of an offline run or sweep, as ``records.resumed`` read and
    checked it (``r``): its dataset read again from the path it names (refused if it changed)."""
    ds = r.info["dataset"]
    data, _ = load_for_env(ds["path"], r.config.env)
    if len(data) != ds["transitions"] or datasets.checksum(data) != ds.get("sha256"):
        raise ConfigError(f"--resume {r.folder}: its dataset {ds['path']} has changed since the "
                          f"run began ({len(data)} transitions now, {ds['transitions']} then)")
    return train_offline(r.config, r.hyper, r.axes, r.seeds, data, Path(r.folder),
                         dataset_path=ds["path"], random_return=ds["ref_random_return"],
                         expert_return=ds["ref_expert_return"], resume=r.info,
                         checkpoints=r.checkpoints, print_fn=print_fn)
