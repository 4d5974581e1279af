"""Resume in one place (issue 53 part 3): a run folder's config.json read once, checked, into
what continuing it needs, whatever kind of run it holds. ``train.py --resume``,
``gnc_brax.train(resume=)``, ``gnc_brax.sweep(resume=)`` and a comparison's cells all call
``resumed``; the rules of a resume (no such folder, not ours, finished, no checkpoint, a budget
that may only be raised, and only for a single run) are written here and nowhere else."""
import dataclasses
from pathlib import Path
from typing import Any, List, Mapping, Optional, Tuple

from gnc_brax.config import (ConfigError, TrainConfig, default_hyper, schedule, validate_config,
                             validate_hyper)
from gnc_brax.offline_config import OfflineConfig, validate_config as validate_offline
from gnc_brax.records import checkpoint, runfolder, runlog
from envs import registry

KINDS = ("run", "sweep", "offline")
DATASET_FIELDS = {"path", "transitions", "ref_random_return", "ref_expert_return"}


@dataclasses.dataclass(frozen=True)
class Resumed:
    """What a run folder asks for when it is continued (its config.json, read once)."""
    folder: Path
    kind: str  # one of KINDS
    info: dict  # the checked config.json
    env: Any = None  # the env's EnvSpec where it is not the registry's (a user's object, or
    # a Playground object built again from the run's recipe); None: config.env names it
    config: Any = None  # a TrainConfig (online runs and sweeps) or an OfflineConfig
    hyper: Optional[dict] = None
    checkpoints: Optional[checkpoint.Schedule] = None
    axes: List[Tuple[str, List[float]]] = dataclasses.field(default_factory=list)  # a sweep's
    seeds: int = 1
    runs_per_batch: Optional[int] = None
    pbt_every: Optional[int] = None


def resumed(run_dir, num_timesteps: Optional[int] = None,
            refused: Mapping[str, str] = {}, env: Optional[str] = None,
            user=None) -> Resumed:
    """``run_dir``'s own request, checked; ``num_timesteps`` raises a single run's budget;
    ``refused``: kind -> the one line for a folder of that kind, said before any other check;
    ``env``: the run's env named again by the user (``--env``), nothing else; ``user``: the
    ``EnvSpec`` of the object handed over again (``gnc_brax.train(env, resume=)``)."""
    run_dir = Path(run_dir)
    info = runlog.read_run_config(run_dir)
    kind = "offline" if info.get("offline") else "sweep" if "sweep" in info else "run"
    if kind in refused:
        raise ConfigError(refused[kind])
    trained = (info.get("config") or {}).get("env")
    if env is not None and env != trained:
        raise ConfigError(f"--env {env}: the run in {run_dir} trained {trained}")
    if kind == "offline":
        if num_timesteps is not None:
            raise ConfigError("an offline run's budget can't be raised on --resume")
        return offline_resumed(run_dir, info)
    if not run_dir.is_dir():
        raise ConfigError(f"--resume {run_dir}: no such folder")
    # The run's env where the registry can't name it: the object again, or one built again
    # from the recipe the run recorded (a Playground object's).
    try:
        spec = (user if user is not None and user.name == trained
                else registry.recorded_spec(info))
    except registry.UnknownEnvError as e:
        raise ConfigError(f"--resume {run_dir}: {e}") from None
    config, hyper, checkpoints = settings_of(run_dir, info, num_timesteps, spec)
    if kind == "run":
        return Resumed(run_dir, "run", info, spec, config, hyper, checkpoints)
    if num_timesteps is not None:
        raise ConfigError("a sweep's budget can't be raised on --resume")
    sweep = info["sweep"]
    return Resumed(run_dir, "sweep", info, spec, config, hyper, checkpoints,
                   axes=[(a["name"], [float(v) for v in a["values"]]) for a in sweep["axes"]],
                   seeds=int(sweep["seeds"]), runs_per_batch=int(sweep["runs_per_batch"]),
                   pbt_every=(sweep.get("pbt") or {}).get("every"))


def offline_resumed(run_dir: Path, info: dict) -> Resumed:
    """An offline run's or sweep's resume: its config and values checked as their flags were
    (config.json edited by hand), not finished; its dataset is ``info["dataset"]``, read again
    and compared by the caller (``offline.cli.resume_offline``)."""
    try:
        config = OfflineConfig(**info["config"])
        if not DATASET_FIELDS <= set(info["dataset"]):
            raise KeyError("dataset")
        validate_offline(config)
        validate_hyper(config.algo, info["hyper"])
    except (KeyError, TypeError, AttributeError):
        raise ConfigError(f"--resume {run_dir}: not an offline run folder of this version") from None
    if runlog.is_finished(run_dir):
        raise ConfigError(f"--resume {run_dir}: the run is finished, nothing to resume")
    sweep = info.get("sweep", {})
    try:
        schedule_ = checkpoint.Schedule.checked(**info.get("run", {}).get("checkpoint", {}))
    except (TypeError, ValueError) as e:
        raise ConfigError(f"--resume {run_dir}: config.json's run.checkpoint: {e}; refusing to "
                          f"resume") from None
    return Resumed(run_dir, "offline", info, None, config, dict(info["hyper"]), schedule_,
                   axes=[(a["name"], [float(v) for v in a["values"]])
                         for a in sweep.get("axes", [])], seeds=int(sweep.get("seeds", 1)))


def resume_config(run_dir: Path, num_timesteps: Optional[int] = None, spec=None):
    """The saved config of ``run_dir``, with a raised budget: the epoch length stays, so the
    program and the steps done are the same; more epochs are added. ``spec``: as
    ``settings_of``'s."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"--resume {run_dir}: no such folder")
    return settings_of(run_dir, runlog.read_run_config(run_dir), num_timesteps, spec)


def settings_of(run_dir: Path, info: dict, num_timesteps: Optional[int] = None, spec=None):
    """``resume_config`` of a config.json already read (``info``; {} where there is none);
    ``spec``: the run's env where the registry does not know it (``Resumed.env``)."""
    try:
        if not info:  # none there: reading it says so in its one line
            info = runlog.read_config(run_dir)
        # A folder from before --impl stepped on MJX's JAX implementation: resume it there.
        config = TrainConfig(**{"impl": "jax", **info["config"]})
        hyper = dict(info["hyper"])
        validate_config(config, spec)
        if set(hyper) != set(default_hyper(config.algo)):  # another algo's or version's
            raise ConfigError(f"--resume {run_dir}: its config.json's traced values "
                              f"({', '.join(sorted(hyper))}) are not those of its algo "
                              f"{config.algo}: the file was edited, or written by an older "
                              f"version of gnc_brax; its checkpoint can't be resumed (the run "
                              f"still evaluates with --eval)")
        validate_hyper(config.algo, hyper)
    except ConfigError:
        raise
    except Exception:
        raise ConfigError(f"--resume {run_dir}: not a run folder of this version "
                          f"(config.json missing or foreign)") from None
    if checkpoint.latest(run_dir) is None:
        live = runfolder.holder(run_dir)
        if live:
            raise ConfigError(f"--resume {run_dir}: the run is still running ({live}) and "
                              f"has written no checkpoint yet; wait for it, or stop it")
        raise ConfigError(f"--resume {run_dir}: no checkpoint to resume from (the run stopped "
                          f"before its first was written); start it again with its command "
                          f"and --overwrite, which replaces only what the run wrote")
    if runlog.is_finished(run_dir) and (num_timesteps in (None, config.num_timesteps)
                                        or "sweep" in info):
        raise ConfigError(f"--resume {run_dir}: the {'sweep' if 'sweep' in info else 'run'} "
                          f"is finished, nothing to resume"
                          + ("" if "sweep" in info else "; a raised --num_timesteps trains it "
                             "further"))
    sched = schedule(config)
    config = dataclasses.replace(config, steps_per_epoch=sched.steps_per_epoch)
    if num_timesteps is not None:
        done = sched.total_env_steps(config)
        per_epoch = sched.steps_per_epoch * config.num_envs
        evals = (num_timesteps - sched.prefill_steps * config.num_envs) // per_epoch
        if evals < config.num_evals:
            raise ConfigError(f"--num_timesteps {num_timesteps} is below the run's budget "
                              f"({done} env steps); it may only be raised")
        if evals == config.num_evals:  # one rule with every other flag beside --resume
            raise ConfigError(f"--num_timesteps {num_timesteps} changes nothing: the run's "
                              f"budget is {done} env steps in {config.num_evals} epochs of "
                              f"{per_epoch}; resume without it, or raise it by an epoch or "
                              f"more to train further")
        config = dataclasses.replace(config, num_timesteps=num_timesteps, num_evals=evals)
    run = info.get("run", {})
    try:
        if "checkpoint" in run:
            schedule_ = checkpoint.Schedule.checked(**run["checkpoint"])
        else:  # folders written before the time-based schedule
            schedule_ = checkpoint.Schedule.checked(every=run.get("checkpoint_every", 1),
                                                    keep=run.get("keep_checkpoints", 2))
    except (TypeError, ValueError) as e:
        raise ConfigError(f"--resume {run_dir}: config.json's run.checkpoint: {e}; refusing to "
                          f"resume") from None
    return config, hyper, schedule_
