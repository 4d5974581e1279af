"""How far the running epoch is, told from inside its compiled loop: on the CPU an epoch can
run for minutes in one XLA call, and the host learns nothing of it until it returns.

The compiled online epoch (``loop``, through ``scan_args``) calls ``reached(done, total)``
through ``jax.debug.callback`` every ``every(total)`` steps (``PARTS`` times an epoch; the
callback's index is the scan's own, unbatched, so a sweep's vmap keeps it a branch, not a
select). The host reads ``fraction()`` and ``seconds_left()`` in its heartbeat
(``console.due``) and when asked to stop. Stdlib only: the signal watcher thread reads it.

The offline epoch does not report: there the reports moved the last bits of td3-bc's and
bcq's golden runs under XLA's default CPU flags (tests/test_golden.py, 2026-12-24).

Measured on the CPU (BENCHMARKS.md, "The epoch's progress from inside it"): its cost is below
the run-to-run noise. Only the CPU's epochs carry it (``wanted``): an accelerator's take
seconds, and a host callback there waits for the device.
"""
import functools
import threading
import time
from typing import Callable, Optional

PARTS = 20  # reports an epoch: every 5% of its steps
_LOCK = threading.Lock()
_NOW = {"since": None, "done": 0, "total": 0, "at": None, "expected_s": None}


def scan_args(step: Callable, state, total: int, reports: bool) -> tuple:
    """``lax.scan``'s arguments for an epoch of ``total`` ``step(state, None)`` calls; with
    ``reports``, each ``every(total)`` steps tell ``reached``."""
    if not reports:
        return step, state, None, total
    import jax  # here alone: the host's readers of this module stay stdlib only
    import jax.numpy as jnp
    n, tell = every(total), functools.partial(reached, total=total)

    def reporting(state, i):
        jax.lax.cond((i + 1) % n == 0, lambda: jax.debug.callback(tell, i + 1), lambda: None)
        return step(state, None)
    return reporting, state, jnp.arange(total, dtype=jnp.int32), total


def every(total: int) -> int:
    """Steps between two reports of an epoch of ``total`` steps."""
    return max(1, total // PARTS)


def wanted(backend: str, processes: int = 1) -> bool:
    """On a CPU of one process (several processes' epochs are one SPMD program, and a host
    callback there is untried: their runs are an accelerator's job)."""
    return backend == "cpu" and processes == 1


def started(expected_s: Optional[float] = None) -> None:
    """The host dispatched an epoch (``expected_s``: how long the last one took, if known)."""
    with _LOCK:
        _NOW.update(since=time.monotonic(), done=0, total=0, at=None, expected_s=expected_s)


def reached(done, total: int) -> None:
    """From inside the compiled epoch: ``done`` of its ``total`` steps are done."""
    with _LOCK:
        if _NOW["since"] is not None:
            _NOW.update(done=int(done), total=int(total), at=time.monotonic())


def ended() -> None:
    with _LOCK:
        _NOW.update(since=None, done=0, total=0, at=None)


def seconds_left(now: Optional[float] = None) -> Optional[float]:
    """The running epoch's time to its end, from its own pace (after a report), else from the
    last epoch's length; None when neither is known or no epoch runs."""
    now = time.monotonic() if now is None else now
    with _LOCK:
        since, done, total, at, expected = (_NOW["since"], _NOW["done"], _NOW["total"],
                                            _NOW["at"], _NOW["expected_s"])
    if since is None:
        return None
    if done and total:  # the pace up to the last report, its time since counted off
        return max(0.0, (at - since) * (total - done) / done - (now - at))
    return None if expected is None else max(0.0, expected - (now - since))


def fraction() -> Optional[float]:
    """The running epoch's part done at its last report, or None before one."""
    with _LOCK:
        done, total, since = _NOW["done"], _NOW["total"], _NOW["since"]
    return done / total if total and since is not None else None
