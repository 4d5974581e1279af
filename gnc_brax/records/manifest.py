"""A folder's manifest: every file and folder our code writes into it, entered before it exists.
What we delete or replace is what a manifest names, never what a name looks like.

``.gnc_brax_manifest.json`` in each folder we keep (a run, its ``checkpoints/`` and
``wandb/``, a sweep's root and its ``runs/``, each member, a comparison and its ``cells/`` tree,
a dataset maker's ``--out``) maps a name to its kind: ``file`` (with its temporaries
``.NAME.*``, which an atomic write leaves when a crash cuts it), ``tree`` (a folder another
library writes whole: one orbax checkpoint, one W&B run's files) or ``folder`` (one of ours,
with a manifest of its own). A tree once complete is sealed: the files its library wrote are
listed (``trees``), and a file put in it later is the user's, refused and never deleted (a
checkpoint rotated away is kept for it). W&B's names are entered as they appear in ``wandb/`` (after
``wandb.init`` and at the end), so a file put there while its run is live is taken for W&B's. An entry is written
atomically before its file, so a crash leaves at most an entry for a file that was never
written, and never a file without one.

Folders written before manifests (gnc_brax before 2026-12-21) have none: a resume starts one
(resuming deletes nothing); whatever would delete or replace their files refuses them, naming
the way out (``rm -r`` it yourself, or another ``--out``).
"""
import json
import os
import re
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Dict, List, Optional

from gnc_brax.errors import ConfigError

NAME = ".gnc_brax_manifest.json"
KINDS = ("file", "tree", "folder")
_LOCK = threading.Lock()  # a checkpoint thread and the loop may enter names at once


def _path(folder) -> Path:
    return Path(folder) / NAME


def kept(folder) -> bool:
    return _path(folder).is_file()


def entries(folder) -> Optional[Dict[str, str]]:
    """The folder's entries, or None where it has no manifest; a damaged one is a
    ConfigError (nothing is deleted on a guess)."""
    read = _read(folder)
    return None if read is None else read["entries"]


def _read(folder) -> Optional[dict]:
    from gnc_brax.records import schemas  # lazy: pydantic
    if not kept(folder):
        return None
    return schemas.read_file(_path(folder), schemas.ManifestFile)


def _trees(folder) -> Dict[str, List[str]]:
    read = _read(folder)
    return {} if read is None else read.get("trees", {})


def found(folder) -> List[str]:
    """What a folder from before manifests held when a resume started its manifest: written by
    the run the old way, so a path of these names is not one that appeared later."""
    read = _read(folder)
    return [] if read is None else read.get("found", [])


def _write(folder: Path, table: Dict[str, str],
           trees: Optional[Dict[str, List[str]]] = None,
           before: Optional[List[str]] = None) -> None:
    """The manifest, atomically; ``trees`` (the seals) kept as they are unless given, and
    only for the entries still there; ``before`` (``found``) kept as it is unless given."""
    from gnc_brax.distributed import is_primary  # lazy: jax
    if not is_primary():
        return
    trees = {k: v for k, v in (_trees(folder) if trees is None else trees).items()
             if table.get(k) == "tree"}
    before = found(folder) if before is None else before
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f"{NAME}.")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump({"gnc_brax_manifest": 1, "entries": table,
                       **({"trees": trees} if trees else {}),
                       **({"found": before} if before else {})}, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, _path(folder))
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def start(folder) -> None:
    """A manifest for ``folder`` (made by us, empty but for what the caller enters next)."""
    folder = Path(folder)
    if not kept(folder):  # a folder from before manifests: what it holds is ``found``
        _write(folder, {}, before=sorted(p.name for p in folder.iterdir()))


def enter(folder, name: str, kind: str = "file", appeared: bool = False) -> None:
    """``name`` entered in ``folder``'s manifest, before it is written (a no-op where the
    folder keeps none: a user's folder, say an ``export_onnx`` target); ``appeared``: after,
    where a library wrote it itself (W&B's files in ``wandb/``)."""
    assert kind in KINDS and "/" not in name, (name, kind)
    from gnc_brax.distributed import is_multiprocess, is_primary  # lazy: jax
    if not is_primary():  # process 0 keeps the manifests
        return
    # Several processes make the run's folders and checkpoints together: one may make a path
    # before process 0 enters it, so the check below holds for one process only.
    appeared = appeared or is_multiprocess()
    with _LOCK:
        table = entries(folder)
        if table is not None and table.get(name) != kind:
            if (name not in table and not appeared and os.path.lexists(Path(folder) / name)
                    and name not in found(folder)):
                # Entered before we write, always: a path there without an entry is not ours
                # (put there while the run went on).
                raise ConfigError(f"{Path(folder) / name} appeared while the run went on and "
                                  f"is not gnc_brax's, so the run stopped rather than replace "
                                  f"it: move it out, then --resume where a checkpoint is kept")
            _write(Path(folder), {**table, name: kind})


def tree_files(path: Path) -> List[str]:
    """Every file under ``path``, relative to it (links as files, never followed)."""
    out = []
    for root, dirs, files in os.walk(path):
        rel = Path(root).relative_to(path)
        out += [str(rel / f) if str(rel) != "." else f for f in files]
        out += [str(rel / d) if str(rel) != "." else d for d in dirs
                if (Path(root) / d).is_symlink()]
    return sorted(out)


def seal(folder, name: str) -> None:
    """Tree ``name`` complete: its files listed, so that one put there later is known as not
    ours."""
    with _LOCK:
        table = entries(folder)
        if table is not None and table.get(name) == "tree":
            _write(Path(folder), table, {**_trees(folder), name: tree_files(Path(folder) / name)})


def foreign_in_tree(folder, name: str) -> List[str]:
    """The files inside tree ``name`` that its seal does not list (none where unsealed: a tree
    of an older version, or one cut short, is its library's whole)."""
    listed = _trees(folder).get(name)
    path = Path(folder) / name
    if listed is None or not path.is_dir() or path.is_symlink():
        return []
    return sorted(set(tree_files(path)) - set(listed))


def claim_outputs(folder, names_: List[str]) -> None:
    """``folder`` made where missing (with a manifest: a folder of ours) and each of ``names_``
    entered to be (re)written there; a file of one of those names that no manifest names as
    ours is a user's, and is one ConfigError before anything is written, never replaced."""
    folder = Path(folder)
    if not folder.exists():
        folder.mkdir(parents=True)
        start(folder)
    theirs = [n for n in names_ if (folder / n).exists() and not names(folder, n)]
    if theirs:
        raise ConfigError(f"{folder} already holds {', '.join(theirs)}, which gnc_brax did not "
                          f"write; nothing of yours is replaced: move it or pick another --out")
    for name in names_:
        enter(folder, name)


def subfolder(parent, name: str) -> Path:
    """``parent/name`` made as a folder of ours (entered, made, given its own manifest)."""
    enter(parent, name, "folder")
    path = Path(parent) / name
    path.mkdir(exist_ok=True)
    start(path)
    return path


ORBAX_TEMPORARY = ".orbax-checkpoint-tmp"  # orbax writes checkpoint N as N.orbax-checkpoint-tmp-T


# tempfile.mkstemp's 8 characters (runlog.atomic_write; datasets.save adds .tmp), or .tmp alone
# (the event file's)
TEMPORARY = re.compile(r"\.(.+?)\.(?:[a-z0-9_]{8}(?:\.tmp)?|tmp)")


def _covered(name: str, table: Dict[str, str]) -> Optional[str]:
    """The entry that ``name`` is, or is a temporary of (``.ENTRY.XXXXXXXX`` for a file,
    ``ENTRY.orbax-checkpoint-tmp-T`` for a tree)."""
    if name in table:
        return name
    torn = TEMPORARY.fullmatch(name)
    if torn and table.get(torn.group(1)) == "file":
        return torn.group(1)
    for entry, kind in table.items():
        if kind == "tree" and name.startswith(entry + ORBAX_TEMPORARY):
            return entry
    return None


def names(folder, name: str) -> bool:
    """Whether ``folder``'s manifest names ``name`` (or it is a temporary of an entry)."""
    return _covered(name, entries(folder) or {}) is not None


def foreign(folder, prefix: str = "") -> List[str]:
    """What is in ``folder`` (and in its folders of ours, deeply) that no manifest names, as
    paths relative to it; a folder with no manifest is all foreign unless it is empty."""
    folder = Path(folder)
    table = entries(folder)
    names = sorted(p.name for p in folder.iterdir() if p.name != NAME)
    if table is None:
        return [prefix + n for n in names]
    trees = _trees(folder)
    out = []
    for name in names:
        entry, path = _covered(name, table), folder / name
        if entry is None:
            out.append(prefix + name + ("/" if path.is_dir() else ""))
        elif table[entry] == "folder" and entry == name:
            if path.is_dir() and not path.is_symlink():
                out += foreign(path, f"{prefix}{name}/")
            else:
                out.append(prefix + name)  # a file where our folder was
        elif table[entry] == "tree" and entry == name and name in trees:
            out += [f"{prefix}{name}/{f}" for f in foreign_in_tree(folder, name)]
    return out


def clear(folder, keep: tuple = ()) -> None:
    """Removes what ``folder``'s manifest names (its folders of ours by their own manifests),
    but ``keep``; the caller checked ``foreign`` first. The manifest then names ``keep``."""
    folder = Path(folder)
    table = entries(folder) or {}
    for p in list(folder.iterdir()):
        entry = _covered(p.name, table)
        if p.name == NAME or entry is None or entry in keep:
            continue
        if table[entry] == "folder" and p.is_dir() and not p.is_symlink():
            clear(p)
            remove(p)
            p.rmdir()
        elif p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    _write(folder, {k: v for k, v in table.items() if k in keep})


def remove(folder) -> None:
    """The folder's manifest itself (and a temporary of it), where nothing else is left."""
    for p in Path(folder).iterdir():
        if p.name.startswith(NAME):
            p.unlink()


def refusal(folder, what: str, names: List[str]) -> ConfigError:
    """The one line for a folder holding what no manifest names."""
    more = f" and {len(names) - 5} more" if len(names) > 5 else ""
    if not kept(folder):
        return ConfigError(f"{what} {folder} has no manifest of what gnc_brax wrote in it (a "
                           f"user's folder, or one written before 2026-12-21), so nothing in it "
                           f"is deleted or replaced: remove it yourself (rm -r) or pick another "
                           f"--out")
    return ConfigError(f"{what} {folder} also holds files that gnc_brax did not write "
                       f"({', '.join(names[:5])}{more}); nothing of yours is deleted or "
                       f"replaced: move them out or pick another --out")
