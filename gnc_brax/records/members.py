"""The runs a run kind drives (``RunSpec``), their folders, and what a sweep member's folder must
hold to resume."""
import dataclasses
import json
from pathlib import Path
from typing import Dict

import jax
import numpy as np

from gnc_brax.errors import ConfigError
from gnc_brax.records import checkpoint, manifest, runlog
from gnc_brax import distributed


@dataclasses.dataclass(frozen=True)
class RunSpec:
    name: str
    seed: int
    hyper: Dict[str, float]  # every traced value of this run
    swept: Dict[str, float]  # the swept ones only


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


def lost_words(status: dict) -> str:
    """How a run was lost: diverged (``describe``), or replaced at a PBT exploit."""
    if status.get("replaced"):
        return f"in epoch {status['epoch']}, replaced at the next exploit"
    return describe(status)


def root_identity(root_info: dict) -> dict:
    """What a run kind's checkpoints record of it (``checkpoint.py``): its config and values,
    its sweep (the device count aside, which a resume may change), its dataset."""
    sweep = {k: v for k, v in (root_info.get("sweep") or {}).items() if k != "devices"}
    return runlog.identity(root_info["config"], root_info["hyper"], sweep=sweep,
                           dataset=(root_info.get("dataset") or {}).get("sha256"))


def plain_json(value):
    return json.loads(json.dumps(value))


def check_member(kind, r: RunSpec, path: Path, root_config: dict, epochs: int,
                 finished: bool) -> dict:
    """Before a resume writes anything: ``path`` holds member ``r`` of this kind of run (the root's
    recorded config with the member's seed, its traced values) and nothing else, with its
    records of epochs 1 to ``epochs`` in order (fewer where it diverged). ``kind``: the
    ``kind.RunKind`` whose member it is. -> the member's config.json, as read."""
    what = f"member {r.name} of {path.parent.parent}"
    if not path.is_dir():
        raise ConfigError(f"{what} is missing ({path}); it can't be resumed: start the runs "
                          f"again with --overwrite")
    try:
        info = runlog.read_config(path)
    except ConfigError as e:
        raise ConfigError(f"{what}: {e}; refusing to resume") from None
    want = {**plain_json(kind.run_info(r)), "config": plain_json({**root_config, "seed": r.seed})}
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
    return info


def member_folder(path: Path) -> Path:
    """A sweep member's folder inside the claimed root: made as a folder of ours (``runs/``
    too), or emptied of a discarded try by its manifest (nothing else in it is touched)."""
    if path.is_dir() and not manifest.kept(path) and any(path.iterdir()):
        raise manifest.refusal(path, "sweep member", [])  # written before manifests
    manifest.subfolder(manifest.subfolder(path.parent.parent, path.parent.name), path.name)
    manifest.clear(path)
    return path
