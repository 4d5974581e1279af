"""A run's deterministic policy as an ONNX file (``gnc_brax.export_onnx``, ``python -m
gnc_brax.inspection --onnx RUN_DIR PATH``), for a robot's computer without JAX.

The file maps ``obs`` [batch, obs_size] float32 to ``action`` [batch, action_size]: the
observation normalizer, the policy network and its squashing, with the run's weights as
constants (jax2onnx traces the same function ``make_policy(params)`` gives JAX). Needs the
``onnx`` extra: ``pip install -e ".[onnx]"``.
"""
import logging
from pathlib import Path

from gnc_brax.inspection.policy import load_policy
from gnc_brax.errors import ConfigError
from gnc_brax.records.runlog import atomic_write

EXTRA = 'pip install -e ".[onnx]"'


def _to_onnx():
    try:
        # jax2onnx logs a traceback for every optional plugin its JAX can't import (dm_pix's).
        logging.getLogger("jax2onnx.plugins.plugin_system").setLevel(logging.ERROR)
        from jax2onnx import to_onnx
    except ImportError:
        raise ConfigError(f"ONNX export needs jax2onnx: {EXTRA}") from None
    return to_onnx


def export_onnx(run_dir, path, environment=None) -> Path:
    """Writes ``run_dir``'s deterministic policy (a finished run's final one, else its latest
    checkpoint's) to ``path`` (.onnx), atomically; ``environment``: as ``load_policy``'s.
    -> the path written."""
    path = Path(path)
    if path.suffix.lower() != ".onnx":
        raise ConfigError(f"--onnx writes ONNX: give a path ending in .onnx, not {path}")
    if not path.parent.is_dir():
        raise ConfigError(f"--onnx {path}: no such folder {path.parent}")
    to_onnx = _to_onnx()
    make_policy, params = load_policy(run_dir, environment)
    atomic_write(path, policy_onnx(make_policy, params, to_onnx).SerializeToString())
    return path


def policy_onnx(make_policy, params, to_onnx=None):
    """The ONNX model (a ``ModelProto``) of ``make_policy(params, deterministic=True)``."""
    import jax
    to_onnx = to_onnx or _to_onnx()
    policy = make_policy(params, deterministic=True)
    obs_size = int(jax.tree_util.tree_leaves(params["normalizer"])[0].shape[-1])
    return to_onnx(lambda obs: policy(obs, None)[0], [("batch", obs_size)],
                   model_name="gnc_brax_policy", input_names=["obs"], output_names=["action"])
