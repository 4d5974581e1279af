"""Claiming a run folder: made (or found) as a folder, locked for the life of the run, checked
empty or replaced as a whole.

``claim(out, fresh, overwrite)`` is a context manager that every run (a single run, a sweep's
root, an offline run, a comparison's cell) holds while it writes:

- the folder is created; a path that is a file, under a file or unwritable is one line;
- an exclusive ``fcntl`` lock on ``out/.lock`` is taken for the run's life (the kernel drops it
  when the process dies, however it dies, so a lock left by a killed run is simply taken over;
  the file names the pid that holds it). A second process gets one line, before it writes;
- a fresh run needs an empty folder; ``--overwrite`` deletes the whole previous run (its
  checkpoints too) but only from a folder that holds nothing but what our runs write, by exact
  name (``OURS``; a sweep's members each checked alike), so that no file of the user's, in the
  folder or in a mistyped ``--out``, is ever deleted: the folder is refused untouched instead.

In a multi-process run process 0 holds the lock, and every process learns its outcome.
"""
import contextlib
import fcntl
import json
import os
import re
import shutil
import socket
import time
from pathlib import Path

from gnc_brax.run import distributed, interrupts
from gnc_brax.errors import ConfigError

LOCK = ".lock"
# What our runs write into a run folder, by exact name (runlog's records, a sweep's summary and
# plots, the loggers' files); everything else in it is the user's and is never removed.
OURS = {"config.json", "metrics.jsonl", "status.json", "params.msgpack", "summary.csv",
        "summary.md", "curves.png", "wandb_run.json", LOCK}
OUR_FOLDERS = {"checkpoints", "wandb"}  # written whole by orbax and W&B
MEMBERS = "runs"  # a sweep's or many-seed run's members: each one a run folder of ours
SUMMARY_PLOT = re.compile(r"[a-z_]+_vs_[A-Za-z0-9_]+\.png")  # summary.py's final-vs-value plots
TORN = re.compile(r"\.(.+)\.[A-Za-z0-9_]{6,}")  # runlog.atomic_write's temporary .NAME.XXXXXX


def _ours(entry: Path) -> bool:
    from gnc_brax.logs.events import PREFIX
    name = entry.name
    if entry.is_dir() and not entry.is_symlink():
        return name in OUR_FOLDERS
    torn = TORN.fullmatch(name)
    return (name in OURS or name.startswith(PREFIX) or bool(SUMMARY_PLOT.fullmatch(name))
            or bool(torn and torn.group(1) in OURS))


def foreign_entries(path: Path, prefix: str = "") -> list:
    """The entries of ``path`` (and of its members under ``runs/``) that no run of ours wrote,
    as paths relative to it."""
    out = []
    for entry in sorted(Path(path).iterdir()):
        if entry.name == MEMBERS and entry.is_dir() and not entry.is_symlink():
            for member in sorted(entry.iterdir()):
                where = f"{prefix}{MEMBERS}/{member.name}"
                if member.is_dir() and not member.is_symlink():  # (its config.json may be
                    out += foreign_entries(member, where + "/")  # the write a crash cut)
                else:
                    out.append(where)
        elif not _ours(entry):
            out.append(prefix + entry.name + ("/" if entry.is_dir() else ""))
    return out


def _our_config(path: Path):
    """The folder's config.json if it is one of our runs', else None."""
    try:
        info = json.loads((path / "config.json").read_text())
    except (OSError, ValueError):
        return None
    ours = isinstance(info, dict) and isinstance(info.get("config"), dict) and "hyper" in info
    return info if ours else None


def _has_our_config(path: Path) -> bool:
    return _our_config(path) is not None


def is_run_folder(path: Path) -> bool:
    """A folder that one of our runs wrote (a run, a sweep, an offline run), holding nothing
    else: its config.json is ours and every entry is one of ours by name."""
    return _has_our_config(Path(path)) and not foreign_entries(path)


def _contents(path: Path):
    return sorted(p.name for p in path.iterdir() if p.name != LOCK)


def _clear(path: Path) -> None:
    """Removes what our runs wrote, by name; ``_check_replaceable`` made sure that is all."""
    for p in path.iterdir():
        if p.name == LOCK:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _check_replaceable(out: Path, overwrite: bool) -> None:
    if not _contents(out):
        return
    if not overwrite:
        from gnc_brax.run import runlog
        what = "a finished run" if runlog.is_finished(out) else "files of another run"
        raise ConfigError(f"--out {out} already holds {what}; pass --overwrite to replace it")
    if not _has_our_config(out):
        raise ConfigError(f"--out {out} holds files that are not a gnc_brax run "
                          f"({', '.join(_contents(out)[:5])}); --overwrite deletes only run "
                          f"folders: remove them yourself or pick another --out")
    foreign = foreign_entries(out)
    if foreign:
        more = f" and {len(foreign) - 5} more" if len(foreign) > 5 else ""
        raise ConfigError(f"--out {out} is a run folder that also holds files no run wrote "
                          f"({', '.join(foreign[:5])}{more}); --overwrite removes nothing of "
                          f"yours: move them out or pick another --out")


def _make(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied", str(out))
    except FileExistsError:
        raise ConfigError(f"--out {out}: a file, not a folder") from None
    except OSError as e:
        raise ConfigError(f"--out {out}: can't make the run folder there "
                          f"({e.strerror or type(e).__name__})") from None


def discard_untrained(out: Path, created: bool) -> str:
    """A fresh run stopped before anything was trained (compiling, prefill): what it wrote is
    removed, by name, and the folder too where the run made it, so no folder is left that
    ``--eval`` and ``--resume`` could not use. -> the words for the stop line."""
    out = Path(out)
    try:
        if any((out / "checkpoints").glob("*")) or foreign_entries(out):
            return f"nothing was trained yet ({out})"
        _clear(out)
        (out / LOCK).unlink(missing_ok=True)
        if created:
            out.rmdir()
            return f"nothing was trained yet; removed {out}"
        return f"nothing was trained yet; {out} is empty again"
    except OSError:
        return f"nothing was trained yet ({out})"


_HELD = set()  # folders this process holds: a run inside one of them is its own (compare's cells)


def _sweep_part(path: Path) -> str:
    """'sweep' for a sweep's or many-seed run's root, 'member' for one of its runs (by what
    its config.json says), else ''."""
    info = _our_config(path) or {}
    return "sweep" if "sweep" in info else "member" if "sweep_run" in info else ""


def _check_not_inside_another_run(out: Path) -> None:
    """A fresh run may not write into a folder that belongs to a sweep or many-seed run (its
    members under ``runs/``, or anywhere deeper in the sweep's folder or a member's), nor under
    a folder that another process holds."""
    out = out.resolve()
    if out.parent.name == MEMBERS and _has_our_config(out.parent.parent):
        root = out.parent.parent
        raise ConfigError(f"--out {out} is a member of the runs in {root}: resume those with "
                          f"train.py --resume {root}, or pick another --out")
    for parent in out.parents:
        if parent in _HELD or not (parent / LOCK).is_file():
            continue
        try:
            fd = os.open(parent / LOCK, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            raise ConfigError(f"--out {out} is inside {parent}, which is in use by another run "
                              f"({holder})") from None
        finally:
            os.close(fd)  # a shared lock taken only to look is dropped with it
    for parent in out.parents:
        part = _sweep_part(parent)
        if part == "member" and parent.parent.name == MEMBERS and _sweep_part(
                parent.parent.parent) == "sweep":
            parent, part = parent.parent.parent, "sweep"  # named by its sweep's root
        if part:
            what = "the sweep" if part == "sweep" else "the sweep member"
            raise ConfigError(f"--out {out} is inside {what} in {parent}, whose folder holds "
                              f"only its own runs: pick another --out")


def _lock(out: Path):
    """-> the open lock file, or raises ConfigError naming the process that holds it."""
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise ConfigError(f"{out} is in use by another run ({holder}); wait for it to end "
                          f"or stop it") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since "
                  f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
    return fd


@contextlib.contextmanager
def claim(out, fresh: bool, overwrite: bool = False):
    """Holds ``out`` for a run; yields it as a Path. ``fresh``: a new run (the folder must be
    empty, or replaced with ``overwrite``); otherwise a resume of the run in it."""
    out = Path(out)
    fd, error = None, ""
    created = not out.exists()
    if distributed.is_primary():
        try:
            if fresh:
                _check_not_inside_another_run(out)
                _make(out)
            elif not out.is_dir():
                raise ConfigError(f"--resume {out}: no such folder")
            if fresh:
                _check_replaceable(out, overwrite)  # before a lock file is put in it
            fd = _lock(out)
            if fresh and _contents(out):
                _check_replaceable(out, overwrite)  # again, now that no one else writes
                _clear(out)
        except ConfigError as e:
            error = str(e)
    if distributed.agree_max(int(bool(error))):  # every process fails alike
        if fd is not None:
            os.close(fd)
        raise ConfigError(error or f"process 0 could not claim {out}")
    interrupts.keeping((lambda: discard_untrained(out, created)) if fresh else
                       f"{out} is as it was: the same --resume continues it")
    held = out.resolve()
    _HELD.add(held)
    try:
        yield out
    finally:
        _HELD.discard(held)
        if fd is not None:
            os.close(fd)  # closing the last descriptor drops the lock
