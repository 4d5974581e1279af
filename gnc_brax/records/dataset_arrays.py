"""A dataset's arrays as both layouts hold them (D4RL's flat HDF5 file and Minari's episode
folders): the fields, their checks, the checksum a resumed run verifies, and HDF5 reading with
its size checks. ``datasets`` and ``minari`` are built on these."""
import os
from pathlib import Path

import numpy as np

from gnc_brax.errors import ConfigError
from gnc_brax.types import Dataset


FLOAT_FIELDS = ("observations", "actions", "rewards", "next_observations")


FLAG_FIELDS = ("terminals", "timeouts")


class DatasetError(ConfigError):
    """A dataset that can't be used: reported in one line, exit code 2."""


def checksum(data: Dataset) -> str:
    """sha256 of every array of the dataset: what a resumed run checks it trains on."""
    import hashlib
    digest = hashlib.sha256()
    for name in FLOAT_FIELDS + FLAG_FIELDS:
        digest.update(np.ascontiguousarray(getattr(data, name)).tobytes())
    return digest.hexdigest()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _open(path: Path):
    import h5py
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"dataset {path}: not a readable HDF5 file ({_first_line(e)})") from None


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def _read_array(f, name: str, where: str) -> np.ndarray:
    import h5py
    item = f[name]
    if not isinstance(item, h5py.Dataset):
        raise DatasetError(f"{where}: '{name}' is a group, not an array (dict observation or "
                           f"action spaces are not supported)")
    check_declared_size(item, f"{where}: '{name}'")
    return np.asarray(item[()])


MEMORY_FRACTION = 0.8  # of the host's available memory that one array may take


def check_declared_size(item, where: str) -> None:
    """Before an array is read: the size its header declares against what the file holds (an
    uncompressed array's bytes are all in the file) and against the memory free, so that a
    damaged or forged header is one line, not an allocation of many GiB."""
    need = int(np.prod(item.shape, dtype=np.float64)) * item.dtype.itemsize
    stored = item.id.get_storage_size()
    rows = item.shape[0] if item.shape else 1
    filters = item.id.get_create_plist().get_nfilters()  # compression of any kind
    if filters == 0 and need > 0 and stored < need:
        raise DatasetError(f"{where} declares {rows} rows ({need / 2**20:.1f} MiB) but the file "
                           f"holds {stored / 2**20:.1f} MiB of it: truncated or damaged")
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return
    if need > MEMORY_FRACTION * free:
        raise DatasetError(f"{where} declares {rows} rows ({need / 2**30:.2f} GiB), more than "
                           f"the {free / 2**30:.2f} GiB of memory free")


def _plain(value):
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def validate(data: Dataset, where: str) -> None:
    """Shapes, dtypes and finiteness, each failure one line; flags become bool in place."""
    where = f"dataset {where}"
    for name in FLOAT_FIELDS + FLAG_FIELDS:
        value = getattr(data, name)
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
            kind = getattr(getattr(value, "dtype", None), "name", type(value).__name__)
            raise DatasetError(f"{where}: {name} must hold numbers, not {kind}")
    n = len(data.rewards) if data.rewards.ndim else 0
    if n == 0:
        raise DatasetError(f"{where}: no transitions")
    want = {"observations": 2, "actions": 2, "next_observations": 2, "rewards": 1,
            "terminals": 1, "timeouts": 1}
    for name, ndim in want.items():
        shape = getattr(data, name).shape
        if len(shape) != ndim or shape[0] != n:
            need = f"[{n}, size]" if ndim == 2 else f"[{n}]"
            raise DatasetError(f"{where}: {name} has shape {list(shape)}; expected {need} "
                               f"({n} rewards)")
    if data.next_observations.shape != data.observations.shape:
        raise DatasetError(f"{where}: next_observations has shape "
                           f"{list(data.next_observations.shape)} but observations "
                           f"{list(data.observations.shape)}")
    for name in FLOAT_FIELDS:
        # Checked after the cast to the float32 that training reads: 1e300 becomes inf there.
        with np.errstate(over="ignore"):
            value = getattr(data, name).astype(np.float32, copy=False)
        bad = ~np.isfinite(value.reshape(n, -1)).all(axis=1)
        if bad.any():
            raise DatasetError(f"{where}: {name} holds NaN or inf in float32, the precision "
                               f"training reads ({int(bad.sum())} rows, the first is row "
                               f"{int(np.argmax(bad))}; beyond ±3.4e38 a value overflows)")
        setattr(data, name, value)
    for name in FLAG_FIELDS:
        value = getattr(data, name)
        if value.dtype != bool:
            if not np.isin(value, (0, 1)).all():
                raise DatasetError(f"{where}: {name} must be 0 or 1 (or bool)")
            setattr(data, name, value.astype(bool))
