"""The one run driver: what every run does on the host between its compiled epochs, whatever it
runs (a single online run, a sweep's batches, an offline run or sweep, a comparison's cells).

``RunDriver`` owns the run folder's side of the loop: the wall clock and the rates it reports,
SIGINT/SIGTERM turned into a stop at the next epoch boundary, checkpoints written in the
background as ``checkpoint.Schedule`` says (always after the last epoch and on a stop), the
non-finite stop, and the records. The callers (``runner``, ``sweep``, ``offline.cli``) own their
programs, run axis and devices, and hand the driver each epoch's state and records.

    with RunDriver(run_dir, schedule, resume_hint=...) as driver:
        for i in epochs:
            state, metrics = driver.timed(epoch, state)
            driver.record(run_dir, {...})
            driver.end_epoch(i, state, final=i == last)
"""
import contextlib
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional, Tuple

import numpy as np

from gnc_brax.records import checkpoint, runlog
from gnc_brax.run import console, interrupts
from gnc_brax import distributed, epoch_progress
from gnc_brax.errors import ConfigError
from gnc_brax.launch import LAUNCHED_AT


class NonFiniteError(RuntimeError):
    """A NaN/inf in training under --on_nonfinite stop; the message is one line."""


class PhysicsOverflowError(NonFiniteError):
    """MuJoCo Warp's contacts or constraints outgrew their buffers: the step's physics past
    them is wrong, so the run stops (exit 3, as a NaN)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM: a checkpoint was written; ``code`` is the exit code. A KeyboardInterrupt,
    so that a script's ``except KeyboardInterrupt`` around ``gnc_brax.train`` catches the stop of
    its Ctrl-C (``gnc_brax.Interrupted``)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class StopSignals:
    """Turns SIGINT/SIGTERM into a flag that the epoch loop reads at its next safe point: through
    a command's ``interrupts`` guard once ``arm``ed (before, as while the first epoch compiles, a
    signal stops at once; after, a second one does), else, in a library caller, through Python
    handlers of its own."""

    def __init__(self, kept: Callable[[], str]):
        self.received = None
        self._kept = kept
        self._deferred = None

    def __enter__(self):
        self._old = {}
        if interrupts.installed():  # until armed, a stop keeps what the folder's claim says
            return self
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handlers, no graceful stop
                pass
        return self

    def arm(self) -> None:
        if interrupts.installed() and self._deferred is None:
            interrupts.keeping(self._kept)
            self._deferred = interrupts.deferred(self._handle, self._kept).__enter__()

    def _handle(self, signum, frame=None):
        self.received = signum

    def __exit__(self, *exc):
        if self._deferred is not None:
            self._deferred.__exit__(*exc)
            interrupts.keeping(self._kept)  # what the rest of the command (the final save) keeps
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def kept_metrics(run_dir: Path, last_epoch: int, complete: bool = True) -> list:
    """The records a resume from ``last_epoch``'s checkpoint keeps (later ones, and a torn
    last line, are dropped); with ``complete`` (not for a sweep's member, whose records stop
    where it diverged) a ConfigError, before anything is written, if one is missing."""
    lines = [m for m in runlog.read_metrics(run_dir) if m.get("epoch", 0) <= last_epoch]
    if complete and [m["epoch"] for m in lines] != list(range(1, last_epoch + 1)):
        raise ConfigError(f"{Path(run_dir) / runlog.METRICS} does not hold the records of "
                          f"epochs 1 to {last_epoch} that its checkpoint follows; refusing to "
                          f"resume")
    for field in ("env_steps", "updates"):  # a count edited by hand breaks the order
        counts = [m[field] for m in lines if m.get(field) is not None]
        if any(b < a for a, b in zip(counts, counts[1:])):
            more = "..." if len(counts) > 6 else ""
            raise ConfigError(f"{Path(run_dir) / runlog.METRICS}: its {field} go back from "
                              f"one epoch to the next ({counts[:6]}{more}); edited by hand? "
                              f"refusing to resume")
    return lines


class QuietThreads:
    """While a run drives: an exception that ends a helper thread (orbax's and tensorstore's
    writers, when a disk fills) is kept, not printed as a traceback, since the write that failed
    is reported once, as one line, by ``checkpoint.Writer``. The first few are kept in
    ``errors`` for a debugger."""

    def __enter__(self):
        import threading
        self.errors = []
        self._old = threading.excepthook, sys.unraisablehook
        threading.excepthook = lambda args: self._keep(args.exc_value)
        sys.unraisablehook = lambda args: self._keep(args.exc_value)
        return self

    def _keep(self, error):
        if len(self.errors) < 10:
            self.errors.append(error)

    def __exit__(self, *exc):
        import threading
        threading.excepthook, sys.unraisablehook = self._old


def truncate_metrics(run_dir: Path, last_epoch: int, lines: Optional[list] = None,
                     complete: bool = True) -> None:
    """Rewrites metrics.jsonl as ``kept_metrics`` says."""
    lines = kept_metrics(run_dir, last_epoch, complete) if lines is None else lines
    data = "".join(json.dumps(m, sort_keys=True) + "\n" for m in lines)
    runlog.atomic_write(Path(run_dir) / runlog.METRICS, data.encode())


def too_many_skipped(before: dict, after: dict, limit: Optional[float], update_field: str
                     ) -> Optional[str]:
    """Under --on_nonfinite skip: words for an epoch (between records ``before`` and ``after``)
    that skipped more than ``limit`` of its updates, or for a run that has applied fewer than
    ``MIN_APPLIED`` of its updates so far (whatever the limit: a run that learned nothing is no
    success), else None."""
    if limit is None:
        return None
    skipped = int(after["nonfinite_updates"]) - int(before.get("nonfinite_updates", 0))
    updates = int(after[update_field]) - int(before.get(update_field, 0))
    if updates > 0 and skipped > limit * updates:
        return (f"{skipped} of the epoch's {updates} updates were skipped for NaN/inf "
                f"(more than --max_skipped {limit:g})")
    total, skipped_all = int(after[update_field]), int(after["nonfinite_updates"])
    if total > 0 and total - skipped_all < MIN_APPLIED * total:
        return (f"{skipped_all} of the run's {total} updates were skipped for NaN/inf (it "
                f"applied fewer than {MIN_APPLIED:.0%})")
    return None


MIN_APPLIED = 0.01  # of a run's updates: fewer applied is a diverged run under any limit


def run_clock() -> Tuple[float, str]:
    """Where a run's wall clock starts (``time.perf_counter`` units) and its words: a command's
    launch, so that its start-up lines and the epochs' "wall" read one clock; else the call."""
    if interrupts.installed():  # only commands install it
        return time.perf_counter() - max(time.time() - LAUNCHED_AT, 0.0), "launch"
    return time.perf_counter(), "the call"


class RunDriver:
    """The host loop's bookkeeping for one run folder (a sweep's root holds its checkpoints).

    ``stop_after`` (a checkpoint index) acts like a SIGTERM there, for tests; ``wall_offset``
    carries a resumed run's earlier wall clock."""

    def __init__(self, run_dir: Path, schedule: checkpoint.Schedule, *, resume_hint: str,
                 identity: dict, wall_offset: float = 0.0, stop_after: Optional[int] = None,
                 start: Optional[float] = None):
        self.run_dir = Path(run_dir)
        self.identity = identity  # what every checkpoint records of its run (checkpoint.py)
        self.schedule = schedule
        self.resume_hint = resume_hint
        self.stop_after = stop_after
        self._start = time.perf_counter() if start is None else start
        self._offset = wall_offset
        self.held = 0.0  # seconds the last checkpoint write held the loop
        self.intervals = []  # wall seconds between consecutive epoch ends

    def __enter__(self):
        self.quiet = QuietThreads().__enter__()
        self.writer = checkpoint.Writer(self.run_dir, self.schedule.keep,
                                        self.identity).__enter__()
        self.signals = StopSignals(self.kept).__enter__()
        self._last_write = self._mark = time.perf_counter()
        return self

    def __exit__(self, *exc):
        try:
            self.writer.__exit__(*exc)
        finally:
            self.signals.__exit__(*exc)
            self.quiet.__exit__(*exc)

    def arm(self) -> None:
        """From now on a signal stops the loop at its next epoch's end (a second one at once);
        before, it ends the command at once, keeping what ``kept`` says."""
        self.signals.arm()

    def kept(self) -> str:
        """What stopping now keeps: the last committed checkpoint, and how to go on."""
        epoch = self.writer.last_epoch
        if epoch is None:
            return f"no checkpoint was written yet ({self.run_dir})"
        return f"checkpoint {self.writer.path(epoch)} is kept; continue with: {self.resume_hint}"

    def wall(self) -> float:
        """The run's wall clock, earlier sessions of a resumed run included."""
        return self._offset + time.perf_counter() - self._start

    def restart_clock(self) -> None:
        """The next interval starts now (after a batch's set-up, say)."""
        self._mark = time.perf_counter()

    def timed(self, fn: Callable, *args, compiling: bool = False, during_call=None):
        """``fn(*args)`` with its results fetched to the host: -> (state, host metrics); sets
        ``epoch_s`` (compute) and ``interval_s`` (wall clock since the previous epoch's end).
        An epoch that ``compiling`` its program is left out of the ETA. ``during_call``: a
        context held over the call alone (its compile and dispatch, not the run)."""
        t = time.perf_counter()
        console.doing("compiling and running the first epoch" if compiling else "training an epoch",
                      f"the last took {console.duration(self.interval_s)}"
                      if self.intervals else None)
        epoch_progress.started(float(np.mean(self.intervals[-3:])) if self.intervals else None)
        try:
            with during_call or contextlib.nullcontext():
                state, metrics = fn(*args)
            # The call only dispatches: the epoch runs until its metrics reach the host.
            metrics = distributed.to_host(metrics)
        finally:
            epoch_progress.ended()
        console.doing("writing the records and the checkpoint")
        now = time.perf_counter()
        self.epoch_s, self.interval_s, self._mark = now - t, now - self._mark, now
        if not compiling:
            self.intervals.append(self.interval_s)
        return state, metrics

    def rates(self, steps: float) -> dict:
        """The record's clock fields for ``steps`` done in the last interval: ``sps`` by wall
        clock (the previous checkpoint write included, ``checkpoint_s``), ``compute_sps`` by
        the epoch's own time."""
        out = dict(wall_s=self.wall(), epoch_s=self.epoch_s, sps=steps / self.interval_s,
                   compute_sps=steps / self.epoch_s, checkpoint_s=self.held)
        self.held = 0.0
        return out

    def seconds_left(self, epochs_left: int) -> float:
        """From the wall clock of the last three epochs that did not compile (NaN before one)."""
        if not epochs_left:
            return 0.0
        return float(np.mean(self.intervals[-3:])) * epochs_left if self.intervals else math.nan

    def nonfinite(self, status_dir: Path, what: str, skipping: bool = False) -> None:
        """Stops the run: its status says why and where the last good checkpoint is (written
        from finite epochs only, with its checksums)."""
        self.writer.wait()
        good = (f"the last good checkpoint is {self.writer.path(self.writer.last_epoch)}"
                if self.writer.last_epoch is not None else "no checkpoint was written yet")
        hint = ("lower the learning rates or --reward_scale of a new run, or allow more with "
                "its --max_skipped" if skipping else
                "a new run with --on_nonfinite skip would skip such updates")
        message = f"{what}; {good}; {hint}"
        runlog.write_json(Path(status_dir) / runlog.STATUS, {"finished": False, "error": message})
        raise NonFiniteError(message)

    def overflowed(self, status_dir: Path, what: str) -> None:
        """Stops the run whose physics overflowed Warp's buffers (``envs.warp``)."""
        self.writer.wait()
        good = (f"the last good checkpoint is {self.writer.path(self.writer.last_epoch)}"
                if self.writer.last_epoch is not None else "no checkpoint was written yet")
        message = (f"{what}: its physics past them is wrong, so the run stopped; {good}; a new "
                   f"run with --impl jax has no such limit")
        runlog.write_json(Path(status_dir) / runlog.STATUS, {"finished": False, "error": message})
        raise PhysicsOverflowError(message)

    def end_epoch(self, index: int, state: Any, final: bool,
                  on_stop: Callable[[], None] = lambda: None, counts: Optional[dict] = None
                  ) -> None:
        """After epoch ``index``'s records: one stops, all stop; a due checkpoint is written
        (in the background); a stop before the end raises ``Interrupted``."""
        signum = distributed.agree_max(self.signals.received or 0)
        stopping = signum > 0 or index == self.stop_after
        due = self.schedule.due(index, time.perf_counter() - self._last_write,
                                final=final or stopping)
        if distributed.agree_max(int(due)):  # the processes' clocks may disagree
            self.held = self.writer.save(index, state, {"wall_s": self.wall(), **(counts or {})})
            self._last_write = time.perf_counter()
        if stopping and not final:
            self.writer.wait()
            on_stop()
            code = 128 + (signum or signal.SIGTERM)
            raise Interrupted(f"stopped by signal {code - 128} after epoch {index}; checkpoint "
                              f"in {self.writer.path(index)}; continue with: "
                              f"{self.resume_hint}", code)
