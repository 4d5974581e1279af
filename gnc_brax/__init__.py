"""GPU-parallel Gradient-Norm Constrained actor-critic on Brax/MJX."""
__version__ = "0.1.0"
