"""Environment registry, wrappers and the tiny test tasks."""
from envs.registry import (REGISTRY, EnvSpec, UnknownEnvError, get_spec, list_envs, make,
                           on_impl, spec_for)

__all__ = ["REGISTRY", "EnvSpec", "UnknownEnvError", "get_spec", "list_envs", "make", "on_impl",
           "spec_for"]
