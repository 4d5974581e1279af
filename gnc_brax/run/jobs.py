"""What the host loop runs (``host_loop.run_job``): a ``Job`` (its programs, its records and its
lines, as data), its runs (``RunSpec``), and what a sweep member's folder must hold to resume."""
import dataclasses
import json
from pathlib import Path
from typing import Callable, Dict, Optional

import jax
import numpy as np

from gnc_brax.errors import ConfigError
from gnc_brax.run import checkpoint, distributed, manifest, runlog


@dataclasses.dataclass(frozen=True)
class RunSpec:
    name: str
    seed: int
    hyper: Dict[str, float]  # every traced value of this run
    swept: Dict[str, float]  # the swept ones only


@dataclasses.dataclass(frozen=True)
class Job:
    label: str  # "gnc on hopper", for the lines printed
    num_epochs: int  # per run
    steps_per_epoch: int  # per run: env steps online, updates offline
    step_field: str  # the record's count: "env_steps" or "updates"
    init: Callable  # (keys, hypers) -> state
    prefill: Callable  # state -> state
    epoch: Callable  # state -> (state, metrics with a leading run axis)
    hypers: Callable  # runs -> the (stacked) Hyper
    saved: Callable  # state -> what params.msgpack keeps
    describe_nonfinite: Callable  # mask -> words
    run_info: Callable  # RunSpec -> that run's config.json
    summarize: Callable  # (root, runs, print_fn) -> rows
    record: Callable = lambda record: record  # the job's own fields of a record
    final: Callable = lambda record: {}  # a finished run's status fields, from its last record
    lone: bool = False  # one run, not a sweep: it writes into the root folder itself
    update_field: str = "grad_steps"  # the record's count of updates
    max_skipped: Optional[float] = None  # under --on_nonfinite skip: the epoch's limit
    # state -> (steps, seconds) of a short timed run on a copy, before a long first epoch:
    # its rate and the ETA come at once, not after the first evaluation.
    probe: Optional[Callable] = None
    # A single online run's own ways (``runner.single_job``); the defaults are a sweep's:
    batched: bool = True  # False: the state and metrics have no run axis (one run, unvmapped)
    # (keys, hypers, restored state or None, wall offset) -> state, its programs compiled (all
    # side by side, with their own lines); None: init and prefill here, the epoch on first call
    start: Optional[Callable] = None
    shardings: Optional[Callable] = None  # state template -> its placement; None: runs axis
    identity: Optional[dict] = None  # what its checkpoints record; None: ``job_identity``
    stop_on_diverged: bool = False  # a run that diverges stops (NonFiniteError), not frozen
    announce: Callable = lambda root: None  # the job's first lines, once its folder is held
    on_resume: Callable = lambda root, done, progress: None  # its own checks of a resume
    progress: Optional[Callable] = None  # (epoch, record, seconds left) -> its line
    closing: Optional[Callable] = None  # (root, last record, wall_s) -> its last line
    resume_call: str = "gnc_brax.sweep"  # the Python call that resumes it, where only Python can
    # Between an epoch's records and its checkpoint (``pbt.make_between``): (state, epoch, runs,
    # their records, the diverged run names) -> (state, {run name: fields added to its record},
    # the diverged runs it replaced, lines to print after the epoch's). With it every run
    # records every epoch, a frozen one too.
    between: Optional[Callable] = None


def run_index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def run_sharding(num_devices: int):
    if num_devices <= 1:
        return None
    mesh = jax.sharding.Mesh(np.array(distributed.mesh_devices()), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))


def run_status(run_dir: Path) -> dict:
    """status.json of a run: finished, diverged (step, epoch, quantity) or stopped."""
    return runlog.read_status(run_dir) if (Path(run_dir) / runlog.STATUS).is_file() else {}


def describe(info: dict) -> str:
    where = (f"env step {info['env_step']}" if "env_step" in info
             else f"update {info.get('update')}")
    return f"non-finite {info['quantity']} at {where} (epoch {info['epoch']})"


def job_identity(root_info: dict) -> dict:
    """What the job's checkpoints record of it (``checkpoint.py``): its config and values,
    its sweep (the device count aside, which a resume may change), its dataset."""
    sweep = {k: v for k, v in (root_info.get("sweep") or {}).items() if k != "devices"}
    return runlog.identity(root_info["config"], root_info["hyper"], sweep=sweep,
                           dataset=(root_info.get("dataset") or {}).get("sha256"))


def plain_json(value):
    return json.loads(json.dumps(value))



def check_member(job: Job, r: RunSpec, path: Path, root_config: dict, epochs: int,
                 finished: bool) -> None:
    """Before a resume writes anything: ``path`` holds member ``r`` of this job (the root's
    recorded config with the member's seed, its traced values) and nothing else, with its
    records of epochs 1 to ``epochs`` in order (fewer where it diverged)."""
    what = f"member {r.name} of {path.parent.parent}"
    if not path.is_dir():
        raise ConfigError(f"{what} is missing ({path}); it can't be resumed: start the runs "
                          f"again with --overwrite")
    try:
        info = runlog.read_config(path)
    except ConfigError as e:
        raise ConfigError(f"{what}: {e}; refusing to resume") from None
    want = {**plain_json(job.run_info(r)), "config": plain_json({**root_config, "seed": r.seed})}
    for part in ("config", "hyper", "sweep_run"):
        if plain_json(info.get(part)) != want.get(part):
            raise ConfigError(f"{what}: its config.json's {part} is not this member's (another "
                              f"run wrote it?); refusing to resume")
    if (path / checkpoint.FOLDER).exists():
        raise ConfigError(f"{what} holds {checkpoint.FOLDER}/, a single run's; another run "
                          f"wrote into it: refusing to resume")
    try:
        epochs_seen = [m.get("epoch") for m in runlog.read_metrics(path)]
    except (OSError, ValueError) as e:
        raise ConfigError(f"{what}: {path / runlog.METRICS} can't be read ({e})") from None
    diverged = run_status(path).get("status") == "diverged"
    kept = [e for e in epochs_seen if isinstance(e, int) and e <= epochs]
    if kept != list(range(1, len(kept) + 1)) or not (len(kept) == epochs or diverged and kept):
        raise ConfigError(f"{what}: {path / runlog.METRICS} holds epochs {epochs_seen[:8]}"
                          f"{'...' if len(epochs_seen) > 8 else ''}, not 1 to {epochs} in "
                          f"order; refusing to resume")
    if finished and not (path / runlog.PARAMS).is_file():
        raise ConfigError(f"{what} finished but has no {runlog.PARAMS}; refusing to resume")


def member_folder(path: Path) -> Path:
    """A sweep member's folder inside the claimed root: made as a folder of ours (``runs/``
    too), or emptied of a discarded try by its manifest (nothing else in it is touched)."""
    if path.is_dir() and not manifest.kept(path) and any(path.iterdir()):
        raise manifest.refusal(path, "sweep member", [])  # written before manifests
    manifest.subfolder(manifest.subfolder(path.parent.parent, path.parent.name), path.name)
    manifest.clear(path)
    return path
