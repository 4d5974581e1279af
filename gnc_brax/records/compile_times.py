"""How long this machine took to compile each program before: the estimate on the "still
compiling" line.

A program read from XLA's persistent cache loads in seconds, so an estimate matters where the
cache misses: another env count or batch size, a new version, the cache deleted. Those change
the compile time little, so the key is the program, the env and algorithm, the machine and the
versions, not every setting. Only real compiles are recorded (a cache hit is seen by the event
JAX records on the compiling thread), in a file beside the cache's own; with the cache off,
nothing is kept and no estimate is given.
"""
import json
import os
import threading
from pathlib import Path
from typing import Dict, Optional

import jax

FILE = "gnc_brax_compile_seconds.json"
_seen = threading.local()  # per compiling thread: did JAX read this program from the cache?
_write = threading.Lock()  # the compiles of one run record side by side


def _listen(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _seen.cache_hit = True


jax.monitoring.register_event_listener(_listen)


def compile_counted(lowered, options: Optional[dict] = None):
    """``lowered.compile(options)`` and whether it was read from the persistent cache."""
    _seen.cache_hit = False
    return lowered.compile(options), _seen.cache_hit


def machine() -> str:
    device = jax.devices()[0]
    cpu = ""
    if device.platform == "cpu":
        try:
            cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                        if line.startswith("model name")), "")
        except OSError:
            pass
    kind = "" if device.device_kind == device.platform else device.device_kind
    return " ".join(part for part in (device.platform, kind, cpu, f"x{os.cpu_count()}") if part)


class CompileTimes:
    """The seconds of earlier real compiles, for programs of ``what`` (say "humanoid gnc")."""

    def __init__(self, what: str, folder: Optional[str] = None):
        folder = folder if folder is not None else jax.config.jax_compilation_cache_dir
        self.path = Path(os.path.expanduser(folder)) / FILE if folder else None
        self.prefix = f"{what} | {machine()} | jax {jax.__version__}"

    def _read(self) -> dict:
        try:
            table = json.loads(self.path.read_text())
            return table if isinstance(table, dict) else {}
        except (OSError, ValueError):  # none yet, or damaged: no estimate, never an error
            return {}

    def earlier(self) -> Dict[str, float]:
        """Program name -> the seconds of its last real compile here, for ``what``."""
        if self.path is None:
            return {}
        end = f" | {self.prefix}"
        return {key[:-len(end)]: float(value) for key, value in self._read().items()
                if key.endswith(end) and isinstance(value, (int, float)) and value > 0}

    def before(self, name: str) -> Optional[float]:
        return self.earlier().get(name)

    def record(self, name: str, seconds: float) -> None:
        if self.path is None:
            return
        try:
            # Not runlog's writer: this file is the machine's, not the run's (a run's records
            # and their fault injection stay the run's own writes).
            with _write:
                table = self._read()
                table[f"{name} | {self.prefix}"] = round(seconds, 1)
                self.path.parent.mkdir(parents=True, exist_ok=True)
                part = self.path.with_name(f".{FILE}.{os.getpid()}")  # then renamed: never torn
                part.write_text(json.dumps(table, indent=1, sort_keys=True))
                os.replace(part, self.path)
        except OSError:  # a read-only or full cache folder costs the estimate, not the run
            pass
