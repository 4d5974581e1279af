"""Ctrl-C and SIGTERM at any moment of a command: exit 128 + N within a second or two, one line
saying what was kept, never a crash.

Python's own SIGINT raises KeyboardInterrupt wherever the main thread is, inside JAX's tracing
say, while XLA compiles on helper threads; unwinding from there and then finalizing the
interpreter under running compiler threads crashed (SIGSEGV), or waited for the compiles to end
(an offline run exited 90 s after "interrupted"). Here a signal never raises:

- its C-level handler writes the signal's number to a pipe (``signal.set_wakeup_fd``), even while
  the main thread is inside a long XLA call, and a watcher thread reads it;
- inside a run's epoch loop (``deferred``, held by ``driver.RunDriver``) the first signal asks for
  a stop at the epoch's end, with a checkpoint (the loop's own exit, 128 + N), if that end is at
  most ``STOP_WAIT_S`` away (``epoch_progress``: a CPU epoch can run for minutes), else ends the
  process at once, keeping the last checkpoint; a second one ends the process at once, keeping
  the last checkpoint (the same signal again within ``ECHO_S`` is
  the first delivered twice, as GNU timeout does: to the command, then to its process group);
- anywhere else (imports, compiling, prefill, evaluation, making a dataset, between a sweep's
  batches) the process ends at once.

It ends with ``os._exit``: no finalization, so nothing waits for a compile or races one. Nothing
is torn by that: run files are written to a temporary name and renamed, a checkpoint counts only
once committed, and a torn last metrics line is dropped on resume.

Only commands install it (``install``, from their ``__main__``); a library caller keeps Python's
KeyboardInterrupt, and ``driver.StopSignals`` its in-process stop.
"""
import os
import signal
import sys
import threading
import time
from typing import Callable, Optional, Union

from gnc_brax import epoch_progress  # stdlib only, as console: cheap before the heavy imports
from gnc_brax.run.console import (OUTPUT, bar_open, closed, left_with_the_signal, log_line,
                                  reader_gone)
from gnc_brax.run.console import duration as console_duration

SIGNALS = (signal.SIGINT, signal.SIGTERM)
ECHO_S = 0.5  # a repeat of the first signal this soon is the same one, not "again"
STOP_WAIT_S = 20.0  # a first signal waits for the epoch's end (and its checkpoint) this long at most
GONE_WAIT_S = 0.3  # a terminal's Ctrl-C ends `| tee` too: how long it may take to go
COMPILE_THREADS = "compile"  # the name prefix of the threads that compile (programs.py)


class _Guard:
    def __init__(self, prog: str):
        self.prog = prog
        self.kept: Callable[[], str] = lambda: "nothing was written"
        self.stop: Optional[Callable[[int], None]] = None  # a loop's stop request, while held
        self.notice = ""  # what the loop does on it
        self.asked = False  # the loop was asked to stop once already
        self.first = (0, 0.0)  # that request's signal and time
        self._read, write = os.pipe()
        os.set_blocking(write, False)
        signal.set_wakeup_fd(write, warn_on_full_buffer=False)
        for sig in SIGNALS:  # the C handler wakes the pipe; this one only keeps Python from raising
            signal.signal(sig, lambda signum, frame: None)
        threading.Thread(target=self._watch, name="interrupts", daemon=True).start()

    def _watch(self) -> None:
        while True:
            data = os.read(self._read, 1)
            if data:
                self.on_signal(data[0])

    def on_signal(self, signum: int) -> None:
        now = time.monotonic()
        if signum == signal.SIGINT and not closed() and reader_gone(2, wait_s=GONE_WAIT_S):
            left_with_the_signal()  # Ctrl-C through `| tee log`: the lines go to the terminal
        left = epoch_progress.seconds_left()
        if self.stop is not None and not self.asked and (left is None or left <= STOP_WAIT_S):
            self.asked, self.first = True, (signum, now)
            soon = "" if left is None else f" (its end in about {console_duration(left)})"
            say(f"{self.prog}: signal {signum}: {self.notice}{soon}; again to stop at once")
            self.stop(signum)
            return
        if self.stop is not None and not self.asked:  # a long epoch: its end is too far to wait
            say(f"{self.prog}: signal {signum}: this epoch ends in about "
                f"{console_duration(left)}, too long to wait: stopping now, what it and any "
                f"epoch since the last checkpoint trained dropped")
        if self.stop is not None and self.first[0] == signum and now - self.first[1] < ECHO_S:
            return  # the same signal delivered twice (GNU timeout: to the command, then its group)
        try:
            kept = self.kept()
        except Exception:  # what was kept can't be told: say so, still exit at once
            kept = "see the run folder"
        say(f"{self.prog}: stopped by signal {signum}; {kept}", last=True)
        end(128 + signum)


_guard: Optional[_Guard] = None


def say(line: str, last: bool = False) -> None:
    """One line on stderr, unbuffered (safe from the watcher thread); on a line of its own,
    never inside a console line being written nor beside a progress bar. ``last``: the
    process's last line: what stdout buffered goes first, and no console line comes after
    (the lock stays held until ``end``'s exit)."""
    held = OUTPUT.acquire(timeout=1.0)  # never wait long on a blocked writer
    try:
        if last:
            _flush(sys.stdout)
        os.write(2, (("\n" if bar_open() else "") + line + "\n").encode())
        if closed():  # stderr to /dev/null by now: the line goes to the run's console.log
            log_line(line + "\n")
    except OSError:
        pass
    finally:
        if held and not last:
            OUTPUT.release()


def _flush(stream) -> None:
    flusher = threading.Thread(target=stream.flush, daemon=True)
    flusher.start()
    flusher.join(1.0)  # never wait on a stream the main thread holds


def end(code: int) -> None:
    """Flushes what was printed and ends the process now, whatever its threads are doing."""
    _flush(sys.stdout)
    _flush(sys.stderr)
    os._exit(code)


def install(prog: str) -> None:
    """A command's handling of SIGINT/SIGTERM, from here to its exit (main thread only)."""
    global _guard
    if _guard is None:
        _guard = _Guard(prog)


def installed() -> bool:
    return _guard is not None


def keeping(what: Union[str, Callable[[], str]]) -> None:
    """What an immediate stop keeps, from now on: words, or a function that gives them."""
    if _guard is not None:
        _guard.kept = what if callable(what) else (lambda: what)


class deferred:
    """While held: the first signal says ``notice`` and calls ``stop(signum)`` (the loop stops
    at its next safe point); a second one ends the process at once, saying ``kept()``. The
    words before are restored after."""

    def __init__(self, stop: Callable[[int], None], kept: Callable[[], str],
                 notice: str = "stopping at the end of this epoch, with a checkpoint"):
        self._stop, self._kept, self._notice = stop, kept, notice

    def __enter__(self):
        if _guard is not None:
            self._before = _guard.kept
            _guard.kept, _guard.stop, _guard.asked = self._kept, self._stop, False
            _guard.notice = self._notice
        return self

    def __exit__(self, *exc):
        if _guard is not None:
            _guard.kept, _guard.stop = self._before, None


def finish(code: int) -> int:
    """A command's exit: at once where compile threads still run (an error before training:
    nothing waits for them); else the normal exit, ``code``."""
    if any(t.name.startswith(COMPILE_THREADS) and t.is_alive() for t in threading.enumerate()):
        end(code)
    return code
