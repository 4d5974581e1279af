"""Offline datasets: D4RL's HDF5 layout on disk, Minari's folders (``records.minari``), and our
own ones made.

    python -m gnc_brax.datasets make --env hopper --kind medium --size 1e6 --out datasets
    python -m gnc_brax.datasets info datasets/hopper-medium.hdf5

A D4RL file holds flat arrays of N transitions: ``observations`` [N, S], ``actions`` [N, A],
``rewards`` [N], ``next_observations`` [N, S], ``terminals`` [N] (true terminations: no
bootstrap) and ``timeouts`` [N] (time limits: bootstrap from ``next_observations``). Ours add
their metadata as HDF5 attributes of the root: the env and its version, the policy and its
return, and the reference returns of a random and of an expert policy for normalized scores.

A Minari dataset is a folder with ``data/main_data.hdf5`` holding one group ``episode_N`` per
episode (``observations`` [T+1, S], ``actions`` [T, A], ``rewards``, ``terminations``,
``truncations`` [T]) and ``data/metadata.json``; ``load`` flattens it to the same arrays and
``save_minari`` writes one.
"""
import os
import json
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from gnc_brax.types import Dataset  # noqa: F401  (datasets.Dataset: the type lives below the loop)
from gnc_brax.records import manifest, minari, schemas
from gnc_brax.records.minari import save_minari  # noqa: F401  (datasets.save_minari)
from gnc_brax.records.dataset_arrays import (FLAG_FIELDS, FLOAT_FIELDS, DatasetError,
                                             _first_line, _open, _plain, _read_array, _umask,
                                             checksum, validate)

REQUIRED = ("observations", "actions", "rewards", "terminals")  # older D4RL files lack the rest
KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")


def normalized_score(ret, random_return: float, expert_return: float):
    """D4RL's ``100 (R - R_random) / (R_expert - R_random)``; NaN without a usable reference."""
    if random_return is None or expert_return is None or expert_return == random_return:
        return float("nan")
    return 100.0 * (np.asarray(ret, np.float64) - random_return) / (expert_return - random_return)


def episode_returns(data: Dataset) -> np.ndarray:
    """Undiscounted returns of the episodes that end inside the data (rows in order)."""
    ends = np.flatnonzero(data.terminals | data.timeouts)
    sums = np.cumsum(data.rewards, dtype=np.float64)
    totals = sums[ends]
    return np.diff(np.concatenate([[0.0], totals]))


def concatenate(parts: List[Dataset], metadata: Dict[str, object]) -> Dataset:
    fields = FLOAT_FIELDS + FLAG_FIELDS
    return Dataset(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in fields},
                   metadata=metadata)


# --- writing ---------------------------------------------------------------------------------

def save(path, data: Dataset) -> Path:
    """D4RL layout, gzip-compressed, metadata as root attributes; written to a temporary file
    and renamed, so a reader never sees half a dataset."""
    import h5py
    validate(data, str(path))
    # The record of the contents, checked by every load: a file edited or truncated after it
    # was written no longer matches and is refused.
    data.metadata.update(transitions=len(data), sha256=checksum(data))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    manifest.enter(path.parent, path.name)  # where the folder keeps one (a make's --out)
    import tempfile
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for name in FLOAT_FIELDS + FLAG_FIELDS:
                f.create_dataset(name, data=getattr(data, name), compression="gzip",
                                 compression_opts=4, chunks=True)
            for key, value in data.metadata.items():  # HDF5 attributes: scalars and strings
                f.attrs[key] = ("" if value is None else json.dumps(value)
                                if isinstance(value, (dict, list)) else value)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide it from the user's group
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)  # a full disk or a stop leaves no half file
        raise
    return path


# --- reading ---------------------------------------------------------------------------------

def load(path, obs_size: Optional[int] = None, action_size: Optional[int] = None,
         env: Optional[str] = None) -> Dataset:
    """A D4RL-layout HDF5 file, or a Minari folder (or its ``main_data.hdf5``), validated.

    With ``obs_size`` / ``action_size`` given, a dataset of another env is refused.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path}: no such file or folder")
    try:
        if path.is_dir():
            main = path / "data" / "main_data.hdf5"
            if not main.is_file():
                raise DatasetError(f"dataset {path}: a folder, but not a Minari dataset (no "
                                   f"data/main_data.hdf5)")
            data = minari.read_minari(main)
        else:
            data = _read_hdf5(path)
    except (OSError, KeyError, TypeError, ValueError) as e:  # damaged files, odd layouts
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"dataset {path}: unreadable ({_first_line(e)})") from None
    validate(data, str(path))
    check_record(data, str(path))
    check_env(data, str(path), obs_size, action_size, env)
    return data


def check_record(data: Dataset, where: str) -> None:
    """A dataset that records its size and checksum (every one ``save`` writes) against its
    arrays: a mismatch means rows were changed after the record was made."""
    meta = data.metadata
    if meta.get("transitions") is not None and meta["transitions"] != len(data):
        raise DatasetError(f"dataset {where}: its record says {meta['transitions']} "
                           f"transitions but it holds {len(data)}: changed after it was made")
    if meta.get("sha256") and meta["sha256"] != checksum(data):
        raise DatasetError(f"dataset {where}: its arrays do not match the sha256 its record "
                           f"holds: changed after it was made (remake it with the record's "
                           f"command)")


def _metadata_group(group) -> dict:
    """D4RL's own files keep scalars (algorithm, policy settings) under a 'metadata' group."""
    import h5py
    out = {}

    def visit(name, item):
        if isinstance(item, h5py.Dataset) and item.shape == ():
            out[f"metadata/{name}"] = _plain(item[()])

    group.visititems(visit)
    return out


def _read_hdf5(path: Path) -> Dataset:
    import h5py
    with _open(path) as f:
        if any(k.startswith("episode_") for k in f.keys()) and "observations" not in f:
            return minari.read_minari(path, f)
        missing = [k for k in REQUIRED if k not in f]
        if missing:
            raise DatasetError(f"dataset {path}: missing key{'s' if len(missing) > 1 else ''} "
                               f"{', '.join(missing)} (a D4RL file holds "
                               f"{', '.join(FLOAT_FIELDS + FLAG_FIELDS)})")
        arrays = {k: _read_array(f, k, f"dataset {path}") for k in FLOAT_FIELDS + FLAG_FIELDS
                  if k in f}
        metadata = {k: _json_attr(_plain(v)) for k, v in f.attrs.items()}
        if isinstance(f.get("metadata"), h5py.Group):
            metadata.update(_metadata_group(f["metadata"]))
    metadata = schemas.check(schemas.DatasetAttrs, metadata, f"dataset {path}: attribute", DatasetError)
    n = len(arrays["rewards"])
    if "timeouts" not in arrays:
        arrays["timeouts"] = np.zeros(n, bool)
    if "next_observations" not in arrays:
        arrays = _next_from_successors(arrays, str(path))
    return Dataset(**arrays, metadata=metadata)


def _next_from_successors(arrays: dict, where: str) -> dict:
    """Older D4RL files have no next_observations: take the next row's observation, and drop
    the rows whose successor starts a new episode after a time limit, and the last row (as
    d4rl.qlearning_dataset does). At a termination the next state is never bootstrapped."""
    obs = arrays["observations"]
    if obs.ndim != 2 or len(obs) < 2:
        raise DatasetError(f"dataset {where}: observations must be [N, S] with N >= 2")
    keep = np.ones(len(obs), bool)
    keep[-1] = False
    keep &= ~np.asarray(arrays["timeouts"], bool).reshape(-1)[:len(obs)]
    nxt = np.concatenate([obs[1:], obs[-1:]])
    out = {k: v[keep] if len(v) == len(obs) else v for k, v in arrays.items()}
    out["next_observations"] = nxt[keep]
    return out


def _json_attr(value):
    """An attribute ``save`` wrote as JSON (a dict or a list: the online run's settings, the
    versions) read back as what it was; any other string stays a string."""
    if isinstance(value, str) and value[:1] in ("{", "["):
        try:
            return json.loads(value)
        except ValueError:
            pass
    return value


# --- checks ----------------------------------------------------------------------------------


ACTION_BOUND = 1.0  # every env's actions lie in [-1, 1] (Brax's convention)


def check_env(data: Dataset, where: str, obs_size: Optional[int], action_size: Optional[int],
              env: Optional[str] = None) -> None:
    """The dataset against the env it trains for: the sizes, and actions within the env's
    bounds (refused, not clipped: a dataset with larger actions was recorded in other units,
    and training on it clipped would learn from actions that were never taken)."""
    label = f"env {env}" if env else "the env"
    for what, have, want in (("observation", data.obs_size, obs_size),
                             ("action", data.action_size, action_size)):
        if want is not None and have != want:
            raise DatasetError(f"dataset {where}: {what} size {have} does not match {label}'s "
                               f"{want}; pass --env with the dataset's env")
    if action_size is not None:
        outside = np.abs(data.actions).max(axis=1) > ACTION_BOUND * (1 + 1e-6)
        if outside.any():
            first = int(np.argmax(outside))
            raise DatasetError(f"dataset {where}: {int(outside.sum())} rows have actions outside "
                               f"{label}'s bounds [-1, 1] (row {first} reaches "
                               f"{float(np.abs(data.actions[first]).max()):.4g}); rescale or "
                               f"clip them into the bounds before training")


def summary(data: Dataset) -> str:
    returns = episode_returns(data)
    lines = [f"{len(data)} transitions, obs {data.obs_size}, action {data.action_size}, "
             f"{int(data.terminals.sum())} terminals, {int(data.timeouts.sum())} timeouts, "
             f"{len(returns)} episodes"
             + (f" (return {returns.mean():.2f}, std {returns.std():.2f})" if len(returns) else "")]
    lines += [f"  {k}: {v}" for k, v in sorted(data.metadata.items())]
    return "\n".join(lines)
