"""Claiming a run folder: made (or found) as a folder, locked for the life of the run, checked
empty or replaced as a whole.

``claim(out, fresh, overwrite)`` is a context manager that every run (a single run, a sweep's
root, an offline run, a comparison's cell) holds while it writes:

- the folder is created; a path that is a file, under a file or unwritable is one line;
- an exclusive ``fcntl`` lock on ``out/.lock`` is taken for the run's life (the kernel drops it
  when the process dies, however it dies, so a lock left by a killed run is simply taken over;
  the file names the pid that holds it). A second process gets one line, before it writes;
- a fresh run needs an empty folder; ``--overwrite`` deletes the whole previous run (its
  checkpoints too) but only from a folder whose manifest (``manifest.py``) names everything in
  it (a sweep's members each checked alike), so that no file of the user's, in the folder or in
  a mistyped ``--out``, is ever deleted: the folder is refused untouched instead. The lock is
  ours only where the manifest names it.

In a multi-process run process 0 holds the lock, and every process learns its outcome. What a
stop keeps and where the console's lines go are the host loop's, not the folder's.
"""
import contextlib
import fcntl
import os
import re
import socket
import time
from pathlib import Path
from typing import Optional

from gnc_brax import distributed
from gnc_brax.records import manifest
from gnc_brax.errors import ConfigError

LOCK = ".lock"
MEMBERS = "runs"  # a sweep's or many-seed run's members: each one a run folder of ours
LOCK_LINE = re.compile(r"pid \d+ on \S+ since [0-9-]+ [0-9:]+\n?")  # what _lock writes
# The names a run, sweep or PBT writes in its folders (and rewrites on a resume): one of them
# there that the manifest does not name is the user's, and a resume is refused before it starts.
WRITTEN = re.compile(r"config\.json|metrics\.jsonl|status\.json|params\.msgpack|console\.log|"
                     r"summary\.csv|curves\.png|pbt\.json|pbt_values\.png|wandb_run\.json|"
                     r".+_vs_.+\.png")


def _lock_is_ours(path: Path) -> bool:
    """The manifest names the lock; in a folder from before manifests, a lock file that holds
    our lock line (or nothing: the kernel's lock was taken, the line not yet written)."""
    table = manifest.entries(path)
    if table is not None:
        return LOCK in table
    try:
        return _has_our_config(path) and LOCK_LINE.fullmatch((path / LOCK).read_text()
                                                              or "pid 0 on x since 0 0\n")
    except (OSError, UnicodeDecodeError):
        return False


def foreign_entries(path: Path) -> list:
    """What ``path`` (and its folders of ours, its members under ``runs/`` among them) holds
    that no manifest names, as paths relative to it; a lock of ours aside."""
    found = manifest.foreign(path)
    return [f for f in found if not (f == LOCK and _lock_is_ours(Path(path)))]


def check_resumable(out: Path) -> None:
    """Before a resume writes anything: no file of a name it writes (``WRITTEN``), here or in a
    member's folder, is one that no manifest names (a user's: it would be replaced)."""
    theirs = [f for f in foreign_entries(out) if WRITTEN.fullmatch(f.rstrip("/").split("/")[-1])]
    if theirs:
        more = f" and {len(theirs) - 3} more" if len(theirs) > 3 else ""
        raise ConfigError(f"--resume {out}: it holds {', '.join(theirs[:3])}{more}, which "
                          f"gnc_brax did not write and the run would replace; nothing of yours "
                          f"is replaced: move {'it' if len(theirs) == 1 else 'them'} out, then "
                          f"resume")


def _our_config(path: Path):
    """The folder's config.json if it is one of our runs' (its sections checked; its settings
    may be another version's), else None."""
    from gnc_brax.records import schemas  # lazy: pydantic
    try:
        info = schemas.read_config(path / "config.json", settings=False)
    except ConfigError:
        return None
    return info if "hyper" in info else None


def _has_our_config(path: Path) -> bool:
    return _our_config(path) is not None


def is_run_folder(path: Path) -> bool:
    """A folder that one of our runs wrote (a run, a sweep, an offline run), holding nothing
    else: its config.json is ours and its manifest names every entry."""
    return _has_our_config(Path(path)) and manifest.kept(path) and not foreign_entries(path)


def _contents(path: Path):
    """What the folder holds but its manifest and our lock."""
    return sorted(p.name for p in path.iterdir() if not p.name.startswith(manifest.NAME)
                  and not (p.name == LOCK and _lock_is_ours(path)))


def _clear(path: Path) -> None:
    """Removes what the manifest names, the lock aside; ``_check_replaceable`` made sure
    that is all."""
    manifest.clear(path, keep=(LOCK,))


def _check_replaceable(out: Path, overwrite: bool) -> None:
    if not _contents(out):
        return
    from gnc_brax.records import runlog  # lazy: pydantic
    if not overwrite and (_has_our_config(out) or runlog.is_finished(out)):
        what = "a finished run" if runlog.is_finished(out) else "files of another run"
        raise ConfigError(f"--out {out} already holds {what}; pass --overwrite to replace it")
    if not _has_our_config(out):
        raise ConfigError(f"--out {out} holds files that are not a gnc_brax run "
                          f"({', '.join(_contents(out)[:5])}); --overwrite deletes only run "
                          f"folders: remove them yourself or pick another --out")
    foreign = foreign_entries(out)
    if foreign or not manifest.kept(out):
        raise manifest.refusal(out, "--out", foreign)


def _make(out: Path) -> None:
    try:
        if not out.exists():
            manifest.enter(out.parent, out.name, "folder")  # where the parent is ours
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
    removed, by its manifest, and the folder too where the run made it, so no folder is left
    that ``--eval`` and ``--resume`` could not use. -> the words for the stop line."""
    out = Path(out)
    try:
        # A checkpoint (or one being written) is kept; the folder's own manifest is not one.
        if any(not p.name.startswith(".") for p in (out / "checkpoints").glob("*")) or \
                foreign_entries(out):
            return f"nothing was trained yet ({out})"
        manifest.clear(out)
        manifest.remove(out)
        if created:
            out.rmdir()
            return f"nothing was trained yet; removed {out}"
        return f"nothing was trained yet; {out} is empty again"
    except (OSError, ConfigError):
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
        who = None if parent in _HELD else holder(parent)
        if who is not None:
            raise ConfigError(f"--out {out} is inside {parent}, which is in use by another run "
                              f"({who})")
    for parent in out.parents:
        part = _sweep_part(parent)
        if part == "member" and parent.parent.name == MEMBERS and _sweep_part(
                parent.parent.parent) == "sweep":
            parent, part = parent.parent.parent, "sweep"  # named by its sweep's root
        if part:
            what = "the sweep" if part == "sweep" else "the sweep member"
            raise ConfigError(f"--out {out} is inside {what} in {parent}, whose folder holds "
                              f"only its own runs: pick another --out")


def holder(path: Path) -> Optional[str]:
    """Who holds ``path``'s lock now (its line: pid, host, since), or None where no process
    does."""
    try:
        fd = os.open(Path(path) / LOCK, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None
    except OSError:
        return os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
    finally:
        os.close(fd)  # a shared lock taken only to look is dropped with it


def _lock(out: Path, ours: bool, fresh: bool = True):
    """-> the open lock file, or raises ConfigError naming the process that holds it. A
    ``.lock`` that is not ``ours`` (``_lock_is_ours``, judged before the manifest was started)
    is the user's: refused (a resume's folder is the run's own: no other --out to pick)."""
    if not ours:
        raise ConfigError(f"{out} holds a {LOCK} that gnc_brax did not write (its manifest does "
                          f"not name it); nothing of yours is replaced: move it"
                          + (" or pick another --out" if fresh else ", then resume"))
    manifest.enter(out, LOCK)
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
    if distributed.is_primary():
        try:
            if fresh:
                _check_not_inside_another_run(out)
                _make(out)
            elif not out.is_dir():
                raise ConfigError(f"--resume {out}: no such folder")
            if fresh:
                _check_replaceable(out, overwrite)  # before a lock file is put in it
            lock_ours = not (out / LOCK).exists() or _lock_is_ours(out)
            if not fresh and manifest.kept(out):
                check_resumable(out)
            # A resume of a folder from before manifests starts one (its config.json is read
            # for that alone: a folder with a manifest is known ours without it).
            if fresh or manifest.kept(out) or _has_our_config(out):
                manifest.start(out)
            fd = _lock(out, lock_ours, fresh)
            if fresh and _contents(out):
                _check_replaceable(out, overwrite)  # again, now that no one else writes
                _clear(out)
        except ConfigError as e:
            error = str(e)
    if distributed.agree_max(int(bool(error))):  # every process fails alike
        if fd is not None:
            os.close(fd)
        raise ConfigError(error or f"process 0 could not claim {out}")
    held = out.resolve()
    _HELD.add(held)
    try:
        yield out
    finally:
        _HELD.discard(held)
        if fd is not None:
            os.close(fd)  # closing the last descriptor drops the lock
