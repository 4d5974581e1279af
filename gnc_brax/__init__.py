"""GPU-parallel Gradient-Norm Constrained actor-critic on Brax/MJX.

From Python: ``gnc_brax.train(environment, ...) -> (make_policy, params, metrics)`` and
``gnc_brax.sweep(environment, beta=[...], seeds=N, ...)``,
``gnc_brax.load_policy(RUN_DIR) -> (make_policy, params)``, ``gnc_brax.export_onnx(RUN_DIR, PATH)``
(``gnc_brax/api.py``); from the shell:
``python train.py``. Importing the package stays cheap: the names load on first use.
"""
import time as _time

__version__ = "0.1.0"
LAUNCHED_AT = _time.time()  # about when the process started: start-up is counted from here
__all__ = ["train", "sweep", "load_policy", "export_onnx"]


def __getattr__(name):
    if name in __all__:
        from gnc_brax import api
        return getattr(api, name)
    raise AttributeError(f"module 'gnc_brax' has no attribute {name!r}")
