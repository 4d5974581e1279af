"""What reproduces a run, as its config.json records it: the package versions, the git commit
(and whether the checkout had uncommitted changes), the devices."""
import platform
from pathlib import Path

import jax


def versions() -> dict:
    import importlib.metadata as md
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "numpy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def code_version() -> dict:
    """The git commit of this checkout, and whether it had uncommitted changes (None outside
    a git checkout): what reproduces the run."""
    import subprocess
    root = Path(__file__).resolve().parents[2]

    def git(*args):
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None, "dirty": None}
    return {"git_commit": commit or None, "dirty": dirty if commit else None}


def device_description() -> dict:
    devices = jax.devices()
    return {"platform": devices[0].platform, "kind": devices[0].device_kind,
            "count": len(devices), "processes": jax.process_count()}
