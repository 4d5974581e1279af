"""The update toolkit every agent uses, online and offline (Brax's ``training/gradients.py`` in
spirit): Adam with a traced learning rate, target updates, delayed updates, and the non-finite
guard. Small pure functions over pytrees; nothing here knows an algorithm.
"""
from typing import Dict, Sequence, Tuple

import jax
import jax.numpy as jnp
import optax


def adam_init(params, lr):
    """Adam whose learning rate sits in its state: a traced ``lr`` never recompiles."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr).init(params)


_ADAM = optax.inject_hyperparams(optax.adam)(learning_rate=0.0)  # reads lr from the state


def adam_step(grads, opt_state, params):
    """-> (params moved by one Adam step, its new state)."""
    updates, opt_state = _ADAM.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def with_learning_rate(opt_state, lr):
    """``opt_state`` of ``adam_init`` with its learning rate set to ``lr`` (a schedule's value)."""
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": lr})


def cosine_decay(value, step, total):
    """optax.cosine_decay_schedule(value, total) at ``step``: value -> 0 over ``total`` steps."""
    return value * 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.minimum(step, total) / total))


def where_tree(condition, on_true, on_false):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(condition, a, b), on_true, on_false)


def every(step, period):
    """True on updates period, 2·period, ... (``step`` counts the updates before this one): a
    delayed update (TD3's actor) or a periodic target copy."""
    return (step + 1) % jnp.maximum(jnp.round(period).astype(jnp.int32), 1) == 0


def target_update(target, online, tau, do=True):
    """``(1 - τ) target + τ online`` where ``do`` (Polyak averaging, optax's incremental
    update); with τ = 1 an exact copy (a hard target update)."""
    return jax.tree_util.tree_map(lambda t, p: jnp.where(do, (1 - tau) * t + tau * p, t),
                                  target, online)


def global_norm(grads) -> jax.Array:
    """‖g‖₂ over every array of a gradient pytree (a loss gradient's size, a metric)."""
    return optax.global_norm(grads)


def first_critic(critic_params):
    """The first of a stack of critics (leading axis: the critics)."""
    return jax.tree_util.tree_map(lambda x: x[0], critic_params)


def all_finite(tree) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def health_names(losses: Sequence[str], gradients: Sequence[str]) -> Tuple[str, ...]:
    """The quantities the guard watches, in the order of its bit mask; "parameters" last."""
    return (tuple(f"{n} loss" for n in losses) + tuple(f"{n} gradients" for n in gradients)
            + ("parameters",))


def guard(new, old, losses: Dict[str, jax.Array], gradients: Dict[str, object], skip: bool):
    """The non-finite guard of one update: -> (state, finite, mask).

    ``skip``: every update's losses and gradients are checked and a non-finite update keeps
    ``old`` (the caller counts it). Otherwise only the losses are checked, for the env step of
    the usual case at once; a bad gradient reaches the parameters, which the epoch checks.
    ``mask`` has bit i set for the i-th of ``health_names`` that is not finite.
    """
    checks = [jnp.isfinite(v) for v in losses.values()]
    if skip:
        checks += [all_finite(g) for g in gradients.values()]
    checks = jnp.stack(checks)
    finite = jnp.all(checks)
    mask = jnp.sum(jnp.where(checks, 0, 2 ** jnp.arange(checks.shape[0]))).astype(jnp.int32)
    return (where_tree(finite, new, old) if skip else new), finite, mask


def describe_nonfinite(mask: int, names: Sequence[str]) -> str:
    return ", ".join(q for i, q in enumerate(names) if mask & (1 << i))


def record_nonfinite(state, finite, mask, step):
    """Notes the first non-finite update: ``state.nonfinite_step`` (-1 while none) and what."""
    first = (~finite) & (state.nonfinite_step < 0)
    return state.replace(nonfinite_step=jnp.where(first, step, state.nonfinite_step),
                         nonfinite_what=jnp.where(first, mask, state.nonfinite_what))


def freeze_diverged(start, state, learned: Sequence[str], watched, parameters_bit: int, step,
                    stop: bool):
    """Marks non-finite parameters (``watched``); under ``stop`` a run that has diverged (now
    or earlier) gets back the ``learned`` fields it began the epoch with: it stops learning,
    and its evaluations are of its last finite parameters. A single run stops on the host; in
    a vmapped sweep the other runs go on."""
    state = record_nonfinite(state, all_finite(watched), jnp.int32(1 << parameters_bit), step)
    if not stop:
        return state
    diverged = state.nonfinite_step >= 0
    return state.replace(**{k: where_tree(diverged, getattr(start, k), getattr(state, k))
                            for k in learned})
