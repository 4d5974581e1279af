"""Full checkpoints with orbax: every array of the TrainingState (parameters, targets, optimizer
states, normalizer, replay buffer, env states, RNG keys, counters) plus the host's progress.

Writes are asynchronous: ``Writer.save`` takes a host copy of the state at once (the next
epoch donates the device buffers) and a background thread writes it while training goes on. Orbax writes a step into a temporary folder and renames it when complete, so a kill
during a write leaves the previous checkpoint whole; ``latest`` ignores unfinished folders.
``Schedule`` says when to write: by wall clock (default every 10 minutes) or every N epochs,
and always after the last epoch and on a stop.

Every checkpoint is verified on restore against what it records: its epoch (against the name of
its folder), the identity of its run (every static setting and traced value that fixes what the
run computes, against the run's config: another algo, an edited beta, a copied folder are
refused), the structure of its state, and a sha256 of each array (a flipped bit is refused).
A refusal is one line naming what differs.
"""
import dataclasses
import hashlib
import json
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import jax
import numpy as np

from gnc_brax.errors import ConfigError
from gnc_brax.records import manifest

FOLDER = "checkpoints"
DEFAULT_INTERVAL_S = 600.0


@dataclasses.dataclass(frozen=True)
class Schedule:
    """``every`` epochs if given, else whenever ``interval_s`` of wall clock has passed since
    the last write; always after the last epoch and when the run stops early."""
    every: Optional[int] = None
    interval_s: float = DEFAULT_INTERVAL_S
    keep: int = 2

    def due(self, epoch: int, seconds_since_write: float, final: bool) -> bool:
        if final:
            return True
        if self.every is not None:
            return epoch % self.every == 0
        return seconds_since_write >= self.interval_s

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    # What each field may hold, in words. The flags (``cli.parse``) and a resume's reading of
    # config.json (``checked``) both ask ``fits``: a schedule a run starts with, it resumes with.
    RULES = {"every": "a positive integer", "interval_s": "a number of seconds > 0",
             "keep": "a positive integer"}

    @staticmethod
    def fits(name: str, value) -> bool:
        import math
        if name == "interval_s":  # 0 is refused: "every epoch" is --checkpoint_every 1
            return (not isinstance(value, bool) and isinstance(value, (int, float))
                    and math.isfinite(value) and value > 0)
        return type(value) is int and value >= 1

    @classmethod
    def checked(cls, every=None, interval_s=DEFAULT_INTERVAL_S, keep=2) -> "Schedule":
        """From a run's config.json: every field in its range, or a ValueError naming it."""
        for name, value in (("every", every), ("interval_s", interval_s), ("keep", keep)):
            if not (value is None and name == "every") and not cls.fits(name, value):
                raise ValueError(f"{name} must be {cls.RULES[name]}"
                                 f"{' or null' if name == 'every' else ''}, got {value!r}")
        return cls(every=every, interval_s=float(interval_s), keep=keep)


def _manager(run_dir: Path, create: bool = True):
    """Orbax's manager of the run's checkpoints; it deletes none (``Writer.rotate`` does, a
    checkpoint holding a user's file spared)."""
    import orbax.checkpoint as ocp
    if create:  # each checkpoint is entered in the folder's own manifest as it is written
        manifest.subfolder(run_dir, FOLDER)
    options = ocp.CheckpointManagerOptions(max_to_keep=None, create=create,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(run_dir).absolute() / FOLDER, options=options)


def _payload(state) -> dict:
    """The state's leaves by position; orbax refuses zero-size arrays (MJX has some), which
    restore rebuilds from the template."""
    leaves = jax.tree_util.tree_leaves(state)
    return {f"leaf{i:05d}": x for i, x in enumerate(leaves) if x.size > 0}


def structure(tree) -> str:
    """sha256 of the state's tree: every leaf's path, shape and dtype. A checkpoint records it,
    and a restore into a state of another structure (another version of the code, another
    algorithm or config) is refused instead of filling leaves by position."""
    lines = [f"{jax.tree_util.keystr(path)} {tuple(x.shape)} {np.dtype(x.dtype)}"
             for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def system_reason(error: BaseException) -> str:
    """What the system said, in its words ('No space left on device'), where the error of a
    write carries it (an OSError, or tensorstore's os_error_code); else its first line."""
    import os
    import re
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    code = re.search(r"os_error_code='?(\d+)", str(error))
    if code:
        return os.strerror(int(code.group(1)))
    text = str(error).strip().splitlines()
    return text[0][:200] if text else type(error).__name__


def checksums(payload: dict) -> dict:
    """sha256 of every array's bytes (host copies), by payload key."""
    return {k: hashlib.sha256(np.ascontiguousarray(x).reshape(-1).view(np.uint8)).hexdigest()
            for k, x in payload.items()}


def plain_identity(identity: dict) -> dict:
    """The identity as JSON gives it back (tuples as lists, floats as written)."""
    from gnc_brax.records.runlog import plain  # lazy: pydantic
    return json.loads(json.dumps(plain(identity), sort_keys=True))


def differences(recorded: dict, expected: dict, prefix: str = "") -> list:
    """'beta: 0.1 in the checkpoint, 0.2 in this run' for every value that differs."""
    out = []
    for k in sorted(set(recorded) | set(expected)):
        a, b = recorded.get(k, "(none)"), expected.get(k, "(none)")
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} in the checkpoint, {b!r} in this run")
    return out


def host_copy(payload: dict) -> Optional[dict]:
    """NumPy copies of every array, owned by the host (None where a process holds only some
    shards: those are written from the device arrays, synchronously)."""
    if not all(getattr(x, "is_fully_addressable", True) for x in payload.values()):
        return None
    on_cpu = all(getattr(x, "platform", lambda: "cpu")() == "cpu" for x in payload.values()
                 if isinstance(x, jax.Array))
    if on_cpu:  # np.asarray of a CPU array can alias the buffer that the next epoch donates
        return {k: np.array(x, copy=True) for k, x in payload.items()}
    return jax.device_get(payload)  # one batched device-to-host transfer


class Writer:
    """The checkpoints of one run folder, written in a background thread from a host copy
    (orbax's own asynchronous save still holds the caller for seconds per GiB). Use as a
    context manager: leaving it, normally or by an exception, waits for the write in flight.
    With several processes each holds only its shards: those writes are synchronous."""

    def __init__(self, run_dir: Path, keep: int = 2, identity: Optional[dict] = None):
        self.run_dir = Path(run_dir)
        self.identity = plain_identity(identity or {})
        if jax.process_index() == 0:  # a write that a kill cut short: never committed, gone
            for torn in (self.run_dir / FOLDER).glob("*" + manifest.ORBAX_TEMPORARY + "*"):
                if manifest.names(self.run_dir / FOLDER, torn.name):
                    shutil.rmtree(torn, ignore_errors=True)
        self._manager, self.keep = _manager(run_dir), keep
        self.last_epoch = self._manager.latest_step()  # the newest complete checkpoint
        self.spared: Dict[int, List[str]] = {}  # old checkpoints kept for a user's files in them
        self._thread: Optional[threading.Thread] = None
        self._error: Optional[BaseException] = None

    def save(self, epoch: int, state: Any, progress: dict) -> float:
        """Starts writing ``epoch``'s checkpoint; returns the seconds the caller was held (the
        wait for the previous write, the host copy)."""
        start = time.perf_counter()
        self.wait()  # one write in flight at a time
        progress = {**progress, "epoch": epoch, "structure": structure(state),
                    "identity": self.identity}
        payload = _payload(state)
        self.check_space(payload)
        copy = host_copy(payload)
        if copy is None:  # shards of several processes: no host copy to hash
            self._write(epoch, payload, {**progress, "checksums": None})
        else:
            self._thread = threading.Thread(target=self._write_or_keep_error,
                                            args=(epoch, copy, progress),
                                            name=f"checkpoint-{epoch}")
            self._thread.start()
        return time.perf_counter() - start

    def check_space(self, payload: dict) -> None:
        """A disk without room for the checkpoint is one line before the write starts (a
        write that runs out of room midway fails in orbax's threads, noisily)."""
        import errno
        import shutil
        need = sum(x.nbytes for x in payload.values())
        free = shutil.disk_usage(self.run_dir).free
        if need * 1.05 + 2**20 > free:
            raise OSError(errno.ENOSPC, f"no room for a checkpoint of {need / 2**30:.2f} GiB "
                                        f"({free / 2**30:.2f} GiB free on its disk); "
                                        f"{self.kept()}", str(self.run_dir / FOLDER))

    def _write(self, epoch: int, payload: dict, progress: dict) -> None:
        import orbax.checkpoint as ocp
        if "checksums" not in progress:  # in the writing thread, from the host copy
            progress = {**progress, "checksums": checksums(payload)}
        manifest.enter(self.run_dir / FOLDER, str(epoch), "tree")  # and orbax's temporary
        self._manager.save(epoch, args=ocp.args.Composite(
            state=ocp.args.StandardSave(payload), progress=ocp.args.JsonSave(progress)))
        self._manager.wait_until_finished()
        if jax.process_index() == 0:
            manifest.seal(self.run_dir / FOLDER, str(epoch))
        self.last_epoch = epoch
        self.rotate()

    def rotate(self) -> None:
        """The ``keep`` newest checkpoints stay; an older one goes only where the manifest
        names it and it holds no file that its seal does not list (a user's, never deleted:
        that checkpoint stays, in ``spared``, with those files, or [] where it is not named:
        a folder from before manifests, or one whose manifest was edited)."""
        folder = self.run_dir / FOLDER
        for step in sorted(self._manager.all_steps())[:-self.keep]:
            theirs = manifest.foreign_in_tree(folder, str(step))
            if theirs or not manifest.names(folder, str(step)):
                self.spared[step] = theirs
            else:
                self._manager.delete(step)

    def _write_or_keep_error(self, *args) -> None:
        try:
            self._write(*args)
        except BaseException as e:  # raised in the main thread by wait()
            self._error = e

    def in_flight(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            error, self._error = self._error, None
            raise OSError(f"writing a checkpoint to {self.run_dir / FOLDER} failed: "
                          f"{system_reason(error)}; {self.kept()}")

    def kept(self) -> str:
        """What a failed write leaves to resume from, in words."""
        try:
            last = latest(self.run_dir)
        except ConfigError:  # a user's folder of a checkpoint's name (its own error says so)
            last = self.last_epoch
        return (f"the checkpoint of epoch {last} is kept" if last is not None else
                "there is no earlier checkpoint: this run can't be resumed")

    def path(self, epoch: int) -> Path:
        return self.run_dir / FOLDER / str(epoch)

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def latest(run_dir: Path) -> Optional[int]:
    """The newest complete checkpoint's epoch, or None; a folder of a checkpoint's name that
    the manifest does not name (a user's ``checkpoints/4/``) is refused in one line, before
    orbax reads it: the run would write its own checkpoint there."""
    folder = Path(run_dir) / FOLDER
    if not folder.is_dir():
        return None
    table = manifest.entries(folder)
    if table is not None:  # a folder from before manifests: the steps it held then are ours
        before = manifest.found(folder)
        theirs = sorted((p.name for p in folder.iterdir() if p.name.isdigit()
                         and table.get(p.name) != "tree" and p.name not in before), key=int)
        if theirs:
            raise ConfigError(f"{folder / theirs[0]} is not a checkpoint gnc_brax wrote (the "
                              f"folder's manifest does not name it), and the run writes its "
                              f"checkpoints there by epoch: move it out, then resume")
    manager = _manager(run_dir, create=False)
    step = manager.latest_step()
    manager.close()
    return step


OLDER = " (delete that folder to resume from an older checkpoint)"


def _drop_closed_loop_reports() -> None:
    """After a failed read, tensorstore's reads still in flight finish into orbax's event loop,
    already closed: each is a 'RuntimeError: Event loop is closed' through sys.unraisablehook
    from tensorstore's threads (a traceback around our one line, nothing lost). Those alone are
    dropped. Installed before the first read: a report can come before the failure reaches us."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_closed_loop", False):
        return

    def hook(report):
        if not (isinstance(report.exc_value, RuntimeError)
                and str(report.exc_value) == "Event loop is closed"):
            previous(report)
    hook.drops_closed_loop = True
    sys.unraisablehook = hook


def restore(run_dir: Path, template: Any, identity: dict, epoch: Optional[int] = None,
            shardings: Any = None) -> Tuple[Any, dict, int]:
    """-> (state, progress, epoch), verified. ``template`` is a pytree of ShapeDtypeStructs
    (eval_shape of init); ``identity`` is the run's, as the Writer was given it; ``shardings``,
    a matching pytree, places each leaf (data parallel: every process reads only its own
    shards). A corrupt, foreign or renamed checkpoint is a ConfigError, one line."""
    import orbax.checkpoint as ocp
    epoch = latest(run_dir) if epoch is None else epoch
    if epoch is None:
        raise ConfigError(f"{run_dir} has no checkpoint to resume from")
    where = Path(run_dir) / FOLDER / str(epoch)
    _drop_closed_loop_reports()
    manager = _manager(run_dir, create=False)
    if shardings is not None:
        template = jax.tree_util.tree_map(
            lambda t, s: jax.ShapeDtypeStruct(t.shape, t.dtype, sharding=s), template, shardings)
    abstract = {k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
                for k, x in _payload(template).items()}

    def read(ours: bool = False, **items):
        try:
            return manager.restore(epoch, args=ocp.args.Composite(**items))
        except Exception as e:  # orbax raises many kinds; all mean "not our checkpoint"
            first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
            if ours:  # its progress said it is this run's: unreadable arrays are damage
                raise ConfigError(f"checkpoint {where} is damaged: its arrays can't be read "
                                  f"({first}); refusing it{OLDER}") from None
            raise ConfigError(f"checkpoint {where} can't be read ({first})") from None

    try:
        # What it records first: a foreign checkpoint is refused before its arrays are read.
        progress = dict(read(progress=ocp.args.JsonRestore())["progress"])
        if "identity" not in progress or "structure" not in progress:
            raise ConfigError(f"checkpoint {where} was written by an older version of "
                              f"gnc_brax; it can't be resumed (the run still evaluates with "
                              f"--eval)")
        if progress.get("epoch") != epoch:
            raise ConfigError(f"checkpoint {where} records epoch {progress.get('epoch')}, not "
                              f"{epoch}: its folder was renamed or copied; refusing it")
        differ = differences(progress["identity"], plain_identity(identity))
        if differ:
            raise ConfigError(f"checkpoint {where} belongs to another run than this config "
                              f"describes ({'; '.join(differ[:3])}"
                              f"{f'; {len(differ) - 3} more' if len(differ) > 3 else ''})")
        if progress["structure"] != structure(template):
            raise ConfigError(f"checkpoint {where} holds a state of another structure than "
                              f"this run's (another version of gnc_brax); it can't be resumed "
                              f"(the run still evaluates with --eval)")
        restored = read(ours=True, state=ocp.args.StandardRestore(abstract))
    finally:
        manager.close()
    payload = restored["state"]
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if set(payload) != set(abstract) or any(
            payload[k].shape != abstract[k].shape for k in abstract):
        raise ConfigError(f"checkpoint {epoch} in {run_dir} does not match this run's config")
    if progress.get("checksums") is not None:
        names = {f"leaf{i:05d}": jax.tree_util.keystr(p) for i, (p, _) in
                 enumerate(jax.tree_util.tree_flatten_with_path(template)[0])}
        found = checksums({k: np.asarray(v) for k, v in payload.items()})
        bad = [names[k] for k in sorted(found) if found[k] != progress["checksums"].get(k)]
        if bad:
            raise ConfigError(f"checkpoint {where} is damaged: the data of {len(bad)} "
                              f"arrays ({', '.join(bad[:3])}) differ from their recorded "
                              f"sha256; refusing it{OLDER}")
    import jax.numpy as jnp
    values = [payload.get(f"leaf{i:05d}", None) for i in range(len(leaves))]

    def empty(t):
        if t.sharding is None:
            return jnp.zeros(t.shape, t.dtype)
        return jax.jit(lambda: jnp.zeros(t.shape, t.dtype), out_shardings=t.sharding)()

    # Arrays written from host copies come back as NumPy: place them as the template says.
    values = [empty(t) if v is None else
              jax.device_put(v, t.sharding) if isinstance(v, np.ndarray) else v
              for v, t in zip(values, leaves)]
    return jax.tree_util.tree_unflatten(treedef, values), progress, epoch


def size_on_disk(run_dir: Path, epoch: int) -> int:
    return sum(p.stat().st_size for p in (Path(run_dir) / FOLDER / str(epoch)).rglob("*")
               if p.is_file())
