"""Per-env physics (domain randomization), as Brax's and Playground's ``randomization_fn``.

``randomization_fn(sys, rng) -> (sys_v, in_axes)``: ``rng`` holds one key per env; ``sys_v`` is
the env's physics (a Brax ``System``, a Playground ``mjx.Model``, any pytree the env reads from
the attribute it keeps it in) whose leaves with ``in_axes`` 0 carry one value per env. Brax's
wrapper closes over ``sys_v``; here only those batched leaves live in the env state (one row per
env, so they are drawn from the run's seed, checkpointed, sharded and swept like the rest of the
state) and the other leaves stay the env's own, which ``Physics`` checks.
"""
import contextlib
from typing import Callable, List

import jax
import jax.numpy as jnp
import numpy as np
from envs import warp


def _home(env):
    """(object, attribute) where the env keeps the physics its step reads."""
    target = getattr(env, "physics_home", None)
    if target is not None:
        return target()
    inner = getattr(env, "unwrapped", env)
    for attr in ("sys", "_mjx_model"):
        if hasattr(inner, attr):
            return inner, attr
    raise TypeError(f"environment {type(env).__name__} keeps no physics in .sys or "
                    f"._mjx_model for randomization_fn to change")


@contextlib.contextmanager
def physics_in(env, sys):
    """``env`` reading ``sys`` while a function of it is traced; its own comes back after, so
    no traced value stays behind in the env object (Brax's wrapper leaves the last one)."""
    home, attr = _home(env)
    own = getattr(home, attr)
    setattr(home, attr, sys)
    try:
        yield
    finally:
        setattr(home, attr, own)


class Physics:
    """``num_envs`` draws of ``randomization_fn`` for ``env``: ``draw(key)`` -> the batched
    leaves (a list of ``[num_envs, ...]`` arrays); ``per_env(fn)`` -> ``fn`` vmapped over envs,
    each env tracing it with its own physics."""

    def __init__(self, env, randomization_fn: Callable, num_envs: int):
        self.env, self.fn, self.num_envs = env, randomization_fn, num_envs
        home, attr = _home(env)
        self.own = getattr(home, attr)
        self.leaves, self.treedef = jax.tree_util.tree_flatten(self.own)
        sys_v, in_axes = randomization_fn(self.own, jax.random.split(jax.random.PRNGKey(0),
                                                                     num_envs))
        try:
            axes = self.treedef.flatten_up_to(in_axes)
            drawn = self.treedef.flatten_up_to(sys_v)
        except (ValueError, TypeError) as e:
            raise ValueError(f"randomization_fn: sys_v and in_axes must have the structure of "
                             f"the env's physics ({e})") from None
        if any(a not in (0, None) for a in axes):
            raise ValueError(f"randomization_fn: in_axes leaves must be 0 or None, got "
                             f"{sorted({repr(a) for a in axes} - {'0', 'None'})}")
        self.batched: List[int] = [i for i, a in enumerate(axes) if a == 0]
        if not self.batched:
            raise ValueError("randomization_fn: no leaf has in_axes 0, so every env would get "
                             "the same physics; leave randomization_fn out instead")
        if warp.physics_of(env) is not None:
            paths = [p for p, _ in jax.tree_util.tree_flatten_with_path(self.own)[0]]
            warp.check_batchable([paths[i] for i in self.batched])
        for i, (a, new, own) in enumerate(zip(axes, drawn, self.leaves)):
            if a == 0 and np.shape(new)[:1] != (num_envs,):
                raise ValueError(f"randomization_fn: a leaf with in_axes 0 has shape "
                                 f"{np.shape(new)}, not ({num_envs}, ...): one value per env")
            if a is None and not (np.shape(new) == np.shape(own) and np.array_equal(new, own)):
                raise ValueError("randomization_fn: a leaf with in_axes None differs from the "
                                 "env's own; give it in_axes 0 to change it")

    def draw(self, key: jax.Array) -> list:
        sys_v, _ = self.fn(self.own, jax.random.split(key, self.num_envs))
        drawn = self.treedef.flatten_up_to(sys_v)
        return [jnp.asarray(drawn[i]) for i in self.batched]

    def per_env(self, fn: Callable, nargs: int) -> Callable:
        """``fn(*args)`` of one env -> ``g(batched, *args)`` over the env axis of every arg."""
        def one(batched, *args):
            leaves = list(self.leaves)
            for i, value in zip(self.batched, batched):
                leaves[i] = value
            with physics_in(self.env, jax.tree_util.tree_unflatten(self.treedef, leaves)):
                return fn(*args)
        return jax.vmap(one, in_axes=(0,) + (0,) * nargs)


def batched_step(env, physics: "Physics") -> Callable:
    """The env's step over a batch of envs, ``step(drawn, state, action)``, as one jitted
    function: every program that steps these envs (reset's structure probe, prefill, epoch, an
    evaluation's probe and loop) traces it once, not once per program (MJX's humanoid step:
    about 2 s each), and XLA inlines it into each program."""
    if physics is None:
        step = jax.jit(jax.vmap(env.step))
        return lambda drawn, state, action: step(state, action)
    return jax.jit(physics.per_env(env.step, 2))


def batched(env, physics: "Physics", fn: Callable, nargs: int, drawn) -> Callable:
    """``fn`` over a batch of envs: with their own physics ``drawn`` where ``physics`` is set,
    else plainly vmapped (the path every run without randomization_fn takes, bit for bit)."""
    if physics is None:
        return jax.vmap(fn)
    g = physics.per_env(fn, nargs)
    return lambda *args: g(drawn, *args)
