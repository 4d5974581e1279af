"""What a command prints: plain lines in a log or a pipe; in a terminal, the same lines with a
live progress bar on the last line, redrawn in place (as tqdm's ``write`` does).

A run prints through ``print_fn`` (a plain callable in tests and libraries). Progress goes
through ``show_progress``, which uses the bar where ``print_fn`` is a ``Console`` on a TTY.
"""
import shutil
import sys
import threading
from typing import Callable, Optional, TextIO

BAR_WIDTH = 20
CLEAR = "\r\x1b[K"  # to the line's start, erase it
_OPEN = set()  # consoles with a bar on their last line (a signal's line must start a new one)
# Every console line is one write under this lock: print() writes the text and its newline
# separately, and a signal's last line (interrupts.say) landing between them ended up mid-line,
# followed by an empty one (seen once in CI's ten tries of each interrupt).
OUTPUT = threading.Lock()


def bar_open() -> bool:
    return bool(_OPEN)


class Console:
    def __init__(self, stream: Optional[TextIO] = None):
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = ""

    def __call__(self, line: str) -> None:
        """A line (on a terminal, above the bar, which is redrawn under it)."""
        with OUTPUT:
            if not self.tty:
                self.stream.write(line + "\n")
            else:
                self.stream.write((CLEAR if self._bar else "") + line + "\n" + self._bar)
            self.stream.flush()

    def progress(self, line: str, fraction: float) -> None:
        """The bar, with ``line`` beside it; at 1 it stays as a plain line."""
        if not self.tty:
            return self(line)
        filled = int(round(min(max(fraction, 0.0), 1.0) * BAR_WIDTH))
        columns = shutil.get_terminal_size((100, 20)).columns
        bar = f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {line}"[:max(columns - 1, 10)]
        with OUTPUT:
            if fraction >= 1:
                self._bar = ""
                _OPEN.discard(id(self))
                self.stream.write(CLEAR + bar + "\n")
            else:
                self._bar = bar
                _OPEN.add(id(self))
                self.stream.write(CLEAR + bar)
            self.stream.flush()

    def close(self) -> None:
        """Ends a bar left open (a stop before the end), so what follows starts a line."""
        with OUTPUT:
            _OPEN.discard(id(self))
            if self._bar:
                self._bar = ""
                self.stream.write("\n")
                self.stream.flush()


def show_progress(print_fn: Callable[[str], None], line: str, fraction: float) -> None:
    progress = getattr(print_fn, "progress", None)
    if progress is not None:
        progress(line, fraction)
    else:
        print_fn(line)
