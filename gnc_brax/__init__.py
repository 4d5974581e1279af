"""GPU-parallel Gradient-Norm Constrained actor-critic on Brax/MJX."""
import time as _time

__version__ = "0.1.0"
LAUNCHED_AT = _time.time()  # about when the process started: start-up is counted from here
