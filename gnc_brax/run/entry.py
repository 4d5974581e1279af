"""What the three entry points (``train.py``, ``train.py --offline``, ``train.py --eval``) share:
one error line and its exit code, and Ctrl-C (the compile cache: ``gnc_brax.compile_cache``).

Exit codes: 0 done; 2 bad input (one line, before anything long starts), or the system
refused a write (a full disk, say: one line); 3 a run stopped on a
NaN/inf, or runs of a sweep diverged; 128 + N stopped by signal N after a checkpoint; 130
Ctrl-C before the loop could stop cleanly.
"""
import sys
from typing import Callable

from gnc_brax.run import console
from gnc_brax.run.driver import Interrupted, NonFiniteError
from gnc_brax.errors import ConfigError, one_line


def _say(line: str) -> None:
    """The command's last line, on stderr (or in the run's console.log if stderr's reader is
    gone: a closed pipe must not turn a clean stop into a traceback)."""
    console.write(sys.stderr, line + "\n")


def run_entry(prog: str, body: Callable[[], int]) -> int:
    try:
        return body()
    except ConfigError as e:
        _say(f"{prog}: error: {one_line(e)}")
        return getattr(e, "exit_code", 2)
    except NonFiniteError as e:
        _say(f"{prog}: stopped: {one_line(e)}")
        return 3
    except Interrupted as e:
        _say(f"{prog}: {one_line(e)}")
        return e.code
    except KeyboardInterrupt:
        _say(f"{prog}: interrupted")
        return 130
    except OSError as e:  # a full disk, a folder that vanished: what the system said, once
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        text = e.strerror or (str(e).strip().splitlines() or [type(e).__name__])[0]
        _say(f"{prog}: error: {one_line(text + where)}")
        return 2


def diverged_exit(result, prog: str = "train.py") -> int:
    """3 (as a single run's non-finite stop) when any run of a sweep diverged."""
    lost = (result or {}).get("diverged") or []
    if lost:
        print(f"{prog}: {len(lost)} run{'s' if len(lost) > 1 else ''} diverged (counted in "
              f"the summary): {', '.join(lost)}", file=sys.stderr)
        return 3
    return 0
