"""GPU-parallel Gradient-Norm Constrained actor-critic on Brax/MJX.

The public names (each loads on first use, so importing the package stays cheap):

- ``train(environment, ...) -> (make_policy, params, metrics)``: one run, in the call shape of
  Brax's training functions, on any Brax ``Env``, Playground ``MjxEnv``, registry name or
  ``"package.module:function"``; ``eval_env``, ``randomization_fn``, ``out``, ``resume``.
- ``sweep(environment, beta=[...], seeds=N, ...) -> dict``: the vmapped sweep, every member's
  metrics and the summary rows (diverged members counted).
- ``load_policy(RUN_DIR) -> (make_policy, params)``: a finished run's policy, or its latest
  checkpoint's.
- ``export_onnx(RUN_DIR, PATH)``: the deterministic policy, normalizer inside, as ONNX.
- ``Interrupted``: what ``train`` and ``sweep`` raise when Ctrl-C or SIGTERM stopped them at an
  epoch's end, with a checkpoint (a ``KeyboardInterrupt``; ``.code`` is the exit code).

Their code is in ``gnc_brax/api.py``; ``python train.py`` is the same through flags.
"""
from gnc_brax.launch import LAUNCHED_AT  # noqa: F401  (first: start-up is counted from it)

__version__ = "0.1.0"
__all__ = ["train", "sweep", "load_policy", "export_onnx", "Interrupted"]


def __getattr__(name):  # imported on first use, so that importing the package stays cheap
    if name == "Interrupted":  # a Ctrl-C's stop at an epoch's end, with a checkpoint
        from gnc_brax.run.driver import Interrupted  # lazy: jax
        return Interrupted
    if name == "export_onnx":
        from gnc_brax.inspection import export  # lazy: jax
        return export.export_onnx
    if name in __all__:
        from gnc_brax import api  # lazy: api's modules import this package first
        return getattr(api, name)
    raise AttributeError(f"module 'gnc_brax' has no attribute {name!r}")
