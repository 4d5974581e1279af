"""Minari's dataset layout, read and written: a folder with ``data/main_data.hdf5`` holding one
group ``episode_N`` per episode (``observations`` [T+1, S], ``actions`` [T, A], ``rewards``,
``terminations``, ``truncations`` [T]) and ``data/metadata.json``; read into the flat arrays of
``gnc_brax.datasets.Dataset``, which is what every reader here trains on.
"""
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from gnc_brax.records.dataset_arrays import (FLAG_FIELDS, FLOAT_FIELDS, DatasetError, _first_line,
                                             _open, _plain, _read_array, _umask, checksum,
                                             validate)
from gnc_brax.types import Dataset
from gnc_brax.records import manifest, schemas


def read_minari(main: Path, f=None) -> Dataset:
    where = f"dataset {main}"
    if f is None:
        with _open(main) as f:
            return read_minari(main, f)
    names = sorted((k for k in f.keys() if re.fullmatch(r"episode_\d+", k)),
                   key=lambda k: int(k.split("_")[1]))
    if not names:
        raise DatasetError(f"{where}: no episode_N groups")
    parts = {k: [] for k in FLOAT_FIELDS + FLAG_FIELDS}
    for name in names:
        ep = f[name]
        missing = [k for k in ("observations", "actions", "rewards", "terminations",
                               "truncations") if k not in ep]
        if missing:
            raise DatasetError(f"{where}: {name} is missing {', '.join(missing)}")
        obs = _read_array(ep, "observations", f"{where}: {name}")
        arrays = {k: _read_array(ep, k, f"{where}: {name}")
                  for k in ("actions", "rewards", "terminations", "truncations")}
        steps = len(arrays["rewards"])
        if obs.ndim != 2 or len(obs) != steps + 1:
            raise DatasetError(f"{where}: {name} has observations of shape {obs.shape}; it "
                               f"needs [T+1, S] with T = {steps} steps")
        for key in ("actions", "terminations", "truncations"):
            if len(arrays[key]) != steps:
                raise DatasetError(f"{where}: {name} has {len(arrays[key])} {key} for "
                                   f"{steps} rewards")
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(arrays["actions"])
        parts["rewards"].append(arrays["rewards"])
        parts["terminals"].append(arrays["terminations"])
        parts["timeouts"].append(arrays["truncations"])
    metadata = {k: _plain(v) for k, v in f.attrs.items()}
    meta_json = Path(main).parent / "metadata.json"
    if meta_json.is_file():
        try:
            metadata.update(json.loads(meta_json.read_text()))
        except ValueError as e:
            raise DatasetError(f"dataset {meta_json}: not valid JSON ({e})") from None
    # Minari's reference scores are D4RL's random and expert returns.
    for ours, theirs in (("ref_random_return", "ref_min_score"),
                         ("ref_expert_return", "ref_max_score")):
        if metadata.get(theirs) is not None:
            metadata.setdefault(ours, metadata[theirs])
    metadata.setdefault("env", minari_env_name(metadata))
    metadata = schemas.check(schemas.DatasetAttrs, metadata, f"{where}: attribute", DatasetError)
    try:
        arrays = {k: np.concatenate(v) for k, v in parts.items()}
    except ValueError as e:
        raise DatasetError(f"{where}: episodes disagree in shape ({_first_line(e)})") from None
    return Dataset(**arrays, metadata=metadata)


def minari_env_name(metadata: dict) -> Optional[str]:
    """'Hopper-v5' (from env_spec's id) -> 'hopper', for matching our registry's names."""
    spec = metadata.get("env_spec")
    try:
        spec = json.loads(spec) if isinstance(spec, str) else spec
        env_id = spec.get("id") if isinstance(spec, dict) else None
    except ValueError:
        env_id = None
    return re.sub(r"-v\d+$", "", env_id.split("/")[-1]).lower() if env_id else None


def save_minari(folder, data: Dataset) -> Path:
    """Minari's layout: ``folder/data/main_data.hdf5`` with one group ``episode_N`` per
    episode and ``folder/data/metadata.json`` holding the record (its references as Minari's
    ``ref_min_score`` / ``ref_max_score``); built beside ``folder`` and renamed into place.
    Minari stores whole episodes whose next observation is the next row's: a dataset that
    isn't one is refused, never changed to fit."""
    import h5py
    validate(data, str(folder))
    ends = np.flatnonzero(data.terminals | data.timeouts)
    if not len(ends) or ends[-1] != len(data) - 1:
        raise DatasetError(f"dataset {folder}: its last episode has no end (no terminal or "
                           f"timeout at row {len(data) - 1}); Minari stores whole episodes")
    inside = np.ones(len(data), bool)
    inside[ends] = False
    if not np.array_equal(data.next_observations[inside], data.observations[1:][inside[:-1]]):
        raise DatasetError(f"dataset {folder}: within an episode, next_observations are not the "
                           f"next rows' observations; Minari's layout can't hold them")
    data.metadata.update(transitions=len(data), sha256=checksum(data))
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    manifest.enter(folder.parent, folder.name, "folder")
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".tmp"))
    try:
        (tmp / "data").mkdir()
        starts = np.concatenate([[0], ends[:-1] + 1])
        with h5py.File(tmp / "data" / "main_data.hdf5", "w") as f:
            for i, (a, b) in enumerate(zip(starts, ends + 1)):
                g = f.create_group(f"episode_{i}")
                g.attrs["id"], g.attrs["total_steps"] = i, int(b - a)
                g["observations"] = np.concatenate([data.observations[a:b],
                                                    data.next_observations[b - 1:b]])
                g["actions"], g["rewards"] = data.actions[a:b], data.rewards[a:b]
                g["terminations"], g["truncations"] = data.terminals[a:b], data.timeouts[a:b]
        meta = data.metadata
        (tmp / "data" / "metadata.json").write_text(json.dumps({
            **meta, "dataset_id": f"gnc_brax/{meta.get('env')}/{meta.get('kind', 'data')}-v0",
            "total_episodes": int(len(ends)), "total_steps": int(len(data)),
            "data_format": "hdf5", "ref_min_score": meta.get("ref_random_return"),
            "ref_max_score": meta.get("ref_expert_return")}, indent=1, default=float))
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700, as save's mkstemp
        old = None
        if folder.exists():  # a make's --overwrite: the old one goes only once the new is whole
            old = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.old."))
            os.replace(folder, old / "dataset")
        os.replace(tmp, folder)
        if old:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
