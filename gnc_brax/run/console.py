"""What a command prints: plain lines in a log or a pipe; in a terminal, the same lines with a
live progress bar on the last line, redrawn in place (as tqdm's ``write`` does).

A run prints through ``print_fn`` (a plain callable in tests and libraries). Progress goes
through ``show_progress``, which uses the bar where ``print_fn`` is a ``Console`` on a TTY.

A closed output (the reader of a pipe gone: ``| tee log`` or ``| grep`` killed by the same
Ctrl-C, ``| head``) never costs a run: the stream's descriptor is pointed at /dev/null, so that
no later write raises (a print, the exit's flush), and the lines go on into the held run
folder's ``console.log``, which says when and why (``write``, ``guarded``).
"""
import contextlib
import errno
import os
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Optional, TextIO
from gnc_brax import epoch_progress
from gnc_brax.records import manifest

BAR_WIDTH = 20
CLEAR = "\r\x1b[K"  # to the line's start, erase it
_OPEN = set()  # consoles with a bar on their last line (a signal's line must start a new one)
# Every console line is one write under this lock: print() writes the text and its newline
# separately, and a signal's last line (interrupts.say) landing between them ended up mid-line,
# followed by an empty one (seen once in CI's ten tries of each interrupt).
OUTPUT = threading.Lock()


def bar_open() -> bool:
    return bool(_OPEN)


_HELD: list = []  # the run folders being written (runfolder.claim), innermost last
_LAST: list = []  # the last one released: a command's final line goes there
_CLOSED: dict = {}  # descriptor -> why its reader went away
LOG = "console.log"


def closed() -> bool:
    """Whether an output's reader has gone (its lines go to console.log since)."""
    return bool(_CLOSED)


@contextlib.contextmanager
def holding(folder: Path):
    """``hold(folder)`` while inside: the run folder where the lines go if the output closes."""
    hold(folder)
    try:
        yield folder
    finally:
        hold(None)


def hold(folder: Optional[Path]) -> None:
    """``folder`` is the run folder being written (None: it is released)."""
    if folder is None:
        _LAST[:] = [_HELD.pop()]
    else:
        _HELD.append(Path(folder))


def _closed(error: BaseException) -> bool:
    return isinstance(error, ValueError) or (  # ValueError: a closed file object
        isinstance(error, OSError) and error.errno in (errno.EPIPE, errno.EBADF))


def _silence(stream, why: str) -> None:
    try:
        fd = stream.fileno()
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)
    except (OSError, ValueError, AttributeError):
        fd = id(stream)
    _CLOSED.setdefault(fd, why)


_TERMINAL: list = []  # the controlling terminal, once a signal's lines must reach it


def left_with_the_signal() -> None:
    """A Ctrl-C ended the reader of our pipe with us (``| tee log``): both outputs are
    silenced where they are that pipe, and from now on the lines that go to console.log go to
    the controlling terminal too, so that the user sees the stop's lines (that it is stopping,
    how to resume) where they pressed Ctrl-C."""
    for stream in (sys.stdout, sys.stderr):
        try:
            if reader_gone(stream.fileno()):
                _silence(stream, f"{getattr(stream, 'name', 'output')}: its reader ended "
                                 f"with the signal")
        except (OSError, ValueError, AttributeError):
            pass
    if not _TERMINAL:
        try:
            _TERMINAL.append(os.open("/dev/tty", os.O_WRONLY | os.O_NOCTTY))
        except OSError:  # no controlling terminal (a service, CI): console.log alone
            pass


def reader_gone(fd: int, wait_s: float = 0.0) -> bool:
    """Whether ``fd`` is a pipe whose reader has gone, waiting up to ``wait_s`` for it to go
    (Linux's poll reports POLLERR on a pipe's write end with no reader)."""
    import select
    import stat
    try:
        if not stat.S_ISFIFO(os.fstat(fd).st_mode):
            return False
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        deadline = time.monotonic() + wait_s
        while True:
            if any(event & select.POLLERR for _, event in poller.poll(0)):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
    except (OSError, ValueError):
        return False


def log_line(text: str) -> None:
    """``text`` into the held run folder's console.log (once its output has closed), and to
    the terminal where a signal ended the pipe's reader (``left_with_the_signal``)."""
    for fd in _TERMINAL:
        try:
            os.write(fd, text.replace("\n", "\r\n").encode())
        except OSError:
            pass
    if not (_HELD or _LAST):
        return
    folder = (_HELD or _LAST)[-1]
    try:
        manifest.enter(folder, LOG)
        with open(folder / LOG, "a") as f:
            if f.tell() == 0:
                f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}: the output closed "
                        f"({', '.join(sorted(set(_CLOSED.values())))}); the run goes on, "
                        f"its lines from then on are here\n")
            f.write(text)
    except (OSError, ValueError):
        pass  # the folder's own writes report a full disk


def write(stream, text: str) -> None:
    """``text`` to ``stream``; where its reader has gone, to console.log from then on."""
    if not _CLOSED:
        try:
            stream.write(text)
            stream.flush()
            return
        except (OSError, ValueError) as e:
            if not _closed(e):
                raise
            _silence(stream, f"{getattr(stream, 'name', 'output')}: "
                             f"{getattr(e, 'strerror', None) or type(e).__name__}")
            for other in (sys.stdout, sys.stderr):  # often the same pipe (2>&1)
                if other is not stream:
                    _probe(other)
    log_line(text)


def _probe(stream) -> None:
    try:
        stream.flush()
    except (OSError, ValueError) as e:
        if _closed(e):
            _silence(stream, f"{getattr(stream, 'name', 'output')}: closed")


def guarded(print_fn: Callable[[str], None]) -> Callable[[str], None]:
    """A user's ``print_fn`` (say ``print`` in a script piped to grep) that a closed output
    does not stop (from then on its lines go to console.log), called one line at a time: the
    compile watcher's thread and the loop print at once, and ``print`` writes a line and its
    newline apart (two lines ran together, then an empty one)."""
    if print_fn is None or isinstance(print_fn, Console):
        return print_fn

    def call(line: str) -> None:
        _PHASE["last_line"] = time.monotonic()
        if _CLOSED:
            return log_line(line + "\n")
        try:
            with OUTPUT:
                print_fn(line)
        except (OSError, ValueError) as e:
            if not _closed(e):
                raise
            _silence(sys.stdout, f"stdout: {getattr(e, 'strerror', None) or type(e).__name__}")
            _probe(sys.stderr)
            log_line(line + "\n")
    return call


class Console:
    def __init__(self, stream: Optional[TextIO] = None):
        self._stream = stream  # None: sys.stdout as it is at each line (tests replace it)
        self._bar = ""

    @property
    def stream(self) -> TextIO:
        return self._stream or sys.stdout

    @property
    def tty(self) -> bool:
        return bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, line: str) -> None:
        """A line (on a terminal, above the bar, which is redrawn under it)."""
        _PHASE["last_line"] = time.monotonic()
        with OUTPUT:
            if not self.tty or _CLOSED:
                write(self.stream, line + "\n")
            else:
                write(self.stream, (CLEAR if self._bar else "") + line + "\n" + self._bar)

    def progress(self, line: str, fraction: float) -> None:
        """The bar, with ``line`` beside it; at 1 it stays as a plain line."""
        if not self.tty or _CLOSED:
            return self(line)
        _PHASE["last_line"] = time.monotonic()
        filled = int(round(min(max(fraction, 0.0), 1.0) * BAR_WIDTH))
        columns = shutil.get_terminal_size((100, 20)).columns
        bar = f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {line}"[:max(columns - 1, 10)]
        with OUTPUT:
            if fraction >= 1:
                self._bar = ""
                _OPEN.discard(id(self))
                write(self.stream, CLEAR + bar + "\n")
            else:
                self._bar = bar
                _OPEN.add(id(self))
                write(self.stream, CLEAR + bar)

    def close(self) -> None:
        """Ends a bar left open (a stop before the end), so what follows starts a line."""
        with OUTPUT:
            _OPEN.discard(id(self))
            if self._bar:
                self._bar = ""
                write(self.stream, "\n")


# --- never silent: a line at least every HEARTBEAT_S, whatever the phase ----------------------
HEARTBEAT_S = float(os.environ.get("GNC_BRAX_HEARTBEAT_S", "25"))  # the 30 s promised, with slack
_PHASE = {"what": None, "since": 0.0, "before": None, "last_line": time.monotonic()}
_WATCHED: list = []  # the command's console, once ``watch`` started its heartbeat


def duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds}s" if seconds < 60 else f"{seconds // 60}m{seconds % 60:02d}s"


def doing(what: Optional[str], before: Optional[str] = None) -> None:
    """What the command is doing now (None: nothing worth a heartbeat), and where it is
    known, how long the same took before ("the last took 4m12s")."""
    _PHASE.update(what=what, since=time.monotonic(), before=before)


def mute(muted: bool = True) -> None:
    """No heartbeat until the command ends (a multi-process run's other processes: process 0
    speaks); ``mute(False)`` at its end, for an in-process caller's next command."""
    _PHASE["muted"] = muted


def due(now: float) -> Optional[str]:
    """The heartbeat's line at ``now`` if nothing was printed for HEARTBEAT_S, else None."""
    if (_PHASE["what"] is None or _PHASE.get("muted")
            or now - _PHASE["last_line"] < HEARTBEAT_S):
        return None
    before = f"; {_PHASE['before']}" if _PHASE["before"] else ""
    done, left = epoch_progress.fraction(), epoch_progress.seconds_left(now)
    if done is not None and left is not None:  # from inside a compiled epoch, where it tells
        before += f"; {round(100 * done)}% of its steps done, about {duration(left)} left"
    return f"still {_PHASE['what']} ({duration(now - _PHASE['since'])} so far{before})"


def watch(console: "Console") -> "Console":
    """From now to the command's end, ``console`` says what is going on whenever it has been
    silent for HEARTBEAT_S (a daemon thread; the lines of any phase count)."""
    if not _WATCHED:
        _WATCHED.append(console)
        _beating()
    return _WATCHED[0]


@contextlib.contextmanager
def heard(print_fn: Optional[Callable[[str], None]]):
    """The same for a Python caller's ``print_fn`` (``guarded``), over one call of the API:
    ``gnc_brax.train`` is as never silent as ``train.py`` (None: a silent call stays so)."""
    if print_fn is None:  # a silent call
        yield
        return
    _CALLERS.append(print_fn)
    _beating()
    try:
        yield
    finally:
        _CALLERS.remove(print_fn)


_CALLERS: list = []  # the API calls' print_fns, innermost last
_BEAT: list = []  # the heartbeat's thread, once started


def _beating() -> None:
    def beat():
        while True:
            time.sleep(min(5.0, HEARTBEAT_S / 3))
            sink = _CALLERS[-1] if _CALLERS else (_WATCHED[0] if _WATCHED else None)
            line = due(time.monotonic()) if sink is not None else None
            if line is not None:
                sink(line)
    if not _BEAT:
        _BEAT.append(threading.Thread(target=beat, name="gnc_brax-heartbeat", daemon=True))
        _BEAT[0].start()


def show_progress(print_fn: Callable[[str], None], line: str, fraction: float) -> None:
    progress = getattr(print_fn, "progress", None)
    if progress is not None:
        progress(line, fraction)
    else:
        print_fn(line)
