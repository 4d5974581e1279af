"""The run folder: config.json, metrics.jsonl, params.msgpack, status.json. Every file is
written atomically (a temporary file, then a rename) or appended line by line with fsync.
In a multi-process run only process 0 writes them (the others skip these writes)."""
import csv
import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Dict

import numpy as np

from gnc_brax.records import manifest, schemas
from gnc_brax.distributed import is_primary
from gnc_brax.errors import ConfigError
from envs.registry import PYTHON_PREFIX

STATUS = "status.json"
CONFIG = "config.json"
METRICS = "metrics.jsonl"
PARAMS = "params.msgpack"


# Budget fields: a resume may raise them, so they are not part of a run's identity.
BUDGET = ("num_timesteps", "num_evals", "steps_per_epoch")
_UMASK = os.umask(0o22)
os.umask(_UMASK)


def identity(config: Dict[str, Any], hyper: Dict[str, Any], **more) -> Dict[str, Any]:
    """What fixes the computation of a run, for its checkpoints to record: every static setting
    but the budget, every traced value, and e.g. a sweep's axes."""
    # impl "jax" is left out: the physics every run before --impl existed stepped on, so their
    # checkpoints (whose identity has no impl) resume.
    return {"config": {k: v for k, v in config.items() if k not in BUDGET
                       and not (k == "impl" and v == "jax")}, "hyper": hyper, **more}


def atomic_write(path: Path, data: bytes) -> None:
    if not is_primary():
        return
    path = Path(path)
    manifest.enter(path.parent, path.name)  # before the file (and its temporary) exists
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # as open() would make it (mkstemp makes 0600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def plain(value):
    """JSON-ready: numpy scalars to Python numbers, NaN/inf to null."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, (np.generic, np.ndarray)):
        value = value.item() if np.ndim(value) == 0 else value.tolist()
        return plain(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, obj: Dict[str, Any]) -> None:
    atomic_write(path, (json.dumps(plain(obj), indent=2, sort_keys=True) + "\n").encode())


def write_config(run_dir, obj: Dict[str, Any]) -> Dict[str, Any]:
    """Writes ``run_dir``'s config.json -> what ``read_config`` reads back from it (the text
    written, parsed through the same schema), without reading the file."""
    text = json.dumps(plain(obj), indent=2, sort_keys=True) + "\n"
    path = Path(run_dir) / CONFIG
    atomic_write(path, text.encode())
    return schemas.written_config(text, path)


def read_config(run_dir) -> Dict[str, Any]:
    """``run_dir``'s config.json, checked (``schemas.read_config``)."""
    return schemas.read_config(Path(run_dir) / CONFIG)


def read_status(run_dir) -> Dict[str, Any]:
    return schemas.read_file(Path(run_dir) / STATUS, schemas.StatusFile)


def csv_bytes(rows) -> bytes:
    """``rows`` (dicts of one set of keys) as CSV, for ``atomic_write``."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue().encode()


def append_metrics(run_dir: Path, record: Dict[str, Any]) -> None:
    if not is_primary():
        return
    manifest.enter(run_dir, METRICS)
    with open(Path(run_dir) / METRICS, "a") as f:
        f.write(json.dumps(plain(record), sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_metrics(run_dir: Path):
    """The records of metrics.jsonl, checked line by line (``schemas.parse_metrics``)."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return []
    return schemas.parse_metrics(path.read_text(errors="replace"), str(path))


def is_finished(run_dir: Path) -> bool:
    """Whether status.json says so; a damaged one is a ConfigError."""
    return (Path(run_dir) / STATUS).is_file() and read_status(run_dir).get("finished", False)


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


def format_bytes(n: float) -> str:
    """A size in the unit that shows it: 3.2 MiB, not 0.00 GiB."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}" if unit == "GiB" else f"{n / scale:.1f} {unit}"
    return f"{int(n)} B"


def format_count(n: float) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("K", 1e3)):
        if abs(n) >= size:
            return f"{n / size:.2f}{unit}"
    return f"{n:.0f}"


def progress_line(epoch: int, num_epochs: int, record: Dict[str, Any], total_steps: int,
                  seconds_left: float) -> str:
    """An epoch's line: env steps/s by wall clock (checkpoint writes included), the ETA from
    the wall clock of the last epochs."""
    return (f"[{epoch:>{len(str(num_epochs))}}/{num_epochs}] "
            f"steps {format_count(record['env_steps'])}/{format_count(total_steps)}  "
            f"{format_count(record['sps'])} steps/s  "
            f"eval {record['eval_return']:.1f} (std {record['eval_return_std']:.1f})  "
            f"wall {format_duration(record['wall_s'])}  left ~{format_duration(seconds_left)}")


def read_run_config(run_dir) -> dict:
    """``run_dir``'s config.json, checked ({} where there is none)."""
    return read_config(run_dir) if (Path(run_dir) / CONFIG).is_file() else {}


GIVEN_PARTS = ("eval_env", "randomization_fn")  # what only Python can hand a run again


def python_resume(call: str, run_dir, parts) -> str:
    return f"{call}(env, resume={str(run_dir)!r}" + "".join(f", {p}=..." for p in parts) + ")"


def resume_hint(run_dir, info: dict, call: str = "gnc_brax.train") -> str:
    """How to continue the run or sweep whose config.json is ``info``: the command line, or
    the Python call where only Python can rebuild what it was given (an env object, an
    ``eval_env``, a ``randomization_fn``)."""
    given = info.get("given", {})
    if not str(info.get("config", {}).get("env", "")).startswith(PYTHON_PREFIX) and not given:
        return f"python train.py --resume {run_dir}"
    return python_resume(call, run_dir, [p for p in GIVEN_PARTS if p in given])


def check_given(recorded: dict, given: dict, run_dir, call: str = "gnc_brax.train") -> None:
    """A resume gets the ``eval_env`` and ``randomization_fn`` the run had, by name."""
    for part in GIVEN_PARTS:
        if recorded.get(part) != given.get(part):
            raise ConfigError(
                f"resume {run_dir}: the run had {part} {recorded.get(part) or 'none'}, this "
                f"resume {given.get(part) or 'none'}; pass the run's own: "
                f"{python_resume(call, run_dir, [part])}")
