"""Several processes (one per host, or several on one host) as one logical run, on JAX's own
distributed runtime (``jax.distributed``): every process runs the same SPMD program over the
global device mesh, steps the envs of its own devices, and the gradients of the global batch
are all-reduced by XLA. Process 0 alone writes the run folder and prints; checkpoints are
written by all processes together (orbax), so they need a folder that every host can reach.

Launch, one command per process (the flags may also come from the environment as
GNC_COORDINATOR, GNC_NUM_PROCESSES, GNC_PROCESS_ID):

    python train.py ... --devices all --coordinator HOST0:1234 --num_processes 2 --process_id 0
    python train.py ... --devices all --coordinator HOST0:1234 --num_processes 2 --process_id 1
"""
import os
from typing import Optional

import jax
import numpy as np

from gnc_brax.errors import ConfigError
from envs.quiet import quiet_imports

_settings = None
_joined = False  # set by initialize: single-process code never asks JAX (no early backend start)

ENV_VARS = {"coordinator": "GNC_COORDINATOR", "num_processes": "GNC_NUM_PROCESSES",
            "process_id": "GNC_PROCESS_ID"}


def launch_settings(coordinator: Optional[str], num_processes: Optional[int],
                    process_id: Optional[int]) -> Optional[dict]:
    """The flags, else the environment; None for a single process. Checked, one-line errors."""
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    for name, var in ENV_VARS.items():
        if given[name] is None and os.environ.get(var):
            given[name] = os.environ[var]
    if all(v is None for v in given.values()):
        return None
    missing = [f"--{n}" for n, v in given.items() if v is None]
    if missing:
        raise ConfigError(f"a multi-process run needs --coordinator, --num_processes and "
                          f"--process_id; {', '.join(missing)} missing")
    try:
        count, index = int(given["num_processes"]), int(given["process_id"])
    except ValueError:
        raise ConfigError("--num_processes and --process_id must be integers") from None
    if count <= 0:
        raise ConfigError(f"--num_processes must be a positive integer, got {count}")
    if not 0 <= index < count:
        raise ConfigError(f"--process_id must be in [0, {count}), got {index}")
    host, _, port = str(given["coordinator"]).rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--coordinator must be HOST:PORT, got {given['coordinator']!r}")
    return {"coordinator_address": str(given["coordinator"]), "num_processes": count,
            "process_id": index}


def initialize(settings: Optional[dict], timeout_s: int = 300) -> None:
    """Joins the processes; must run before anything touches a JAX device."""
    global _joined, _settings
    if settings is None or settings["num_processes"] == 1:
        return
    if _joined:
        if settings != _settings:
            raise ConfigError("this process already joined another multi-process run")
        return
    # CPU processes talk through gloo (GPUs use NCCL by themselves).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(initialization_timeout=timeout_s, **settings)
    except Exception as e:  # unreachable coordinator, port taken, a process missing, ...
        text = str(e).strip().splitlines()
        raise ConfigError(f"could not join the {settings['num_processes']} processes at "
                          f"{settings['coordinator_address']} "
                          f"({text[0][:200] if text else type(e).__name__})") from None
    _joined, _settings = True, settings
    if jax.process_count() > 1:
        _mjx_on_local_devices()


def _mjx_on_local_devices() -> None:
    """MJX's put_model and make_data place arrays on ``jax.devices()[0]`` unless told, and in a
    multi-process run that is process 0's device (unreachable from the others; it also enters
    traced resets). Each process keeps its own copy of the model on its own first device."""
    import functools

    with quiet_imports():  # this may be MJX's first import: without its start-up noise
        from mujoco import mjx

    local = jax.local_devices()[0]
    for name in ("put_model", "make_data"):
        original = getattr(mjx, name)
        if not getattr(original, "_gnc_local", False):
            def placed(*args, _original=original, **kwargs):
                kwargs.setdefault("device", local)
                return _original(*args, **kwargs)
            functools.update_wrapper(placed, original)
            placed._gnc_local = True
            setattr(mjx, name, placed)


def is_multiprocess() -> bool:
    return _joined and jax.process_count() > 1


def is_primary() -> bool:
    """Process 0: the one that writes the run folder and prints."""
    return not _joined or jax.process_index() == 0


def to_host(tree):
    """numpy copies of a pytree of (possibly global) arrays: a replicated array is read from a
    local copy; one sharded across processes is gathered from all of them (a collective, so
    every process must call this with the same tree)."""
    from jax.experimental import multihost_utils

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return np.asarray(x)
        if x.sharding.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree_util.tree_map(one, tree)


def device_count() -> int:
    """Devices the run may spread over: this process's, or every process's once joined."""
    return jax.device_count() if is_multiprocess() else jax.local_device_count()


def mesh_devices() -> list:
    return jax.devices() if is_multiprocess() else jax.local_devices()


def barrier(name: str) -> None:
    if is_multiprocess():
        from jax.experimental import multihost_utils
        multihost_utils.sync_global_devices(name)


def agree_max(value: int) -> int:
    """The largest of every process's ``value`` (e.g. a received signal: one process's SIGTERM
    stops them all at the same epoch)."""
    if not is_multiprocess():
        return value
    from jax.experimental import multihost_utils
    return int(np.max(multihost_utils.process_allgather(np.int32(value))))
