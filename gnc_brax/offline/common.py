"""What the offline algorithms share: Adam with a traced learning rate, masked and periodic
updates, and the ``Algorithm`` interface the trainer drives."""
import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import optax


@dataclasses.dataclass(frozen=True)
class Algorithm:
    init: Callable  # (key, hyper) -> params: networks, targets and optimizer states (a pytree)
    update: Callable  # (params, hyper, batch, key, step) -> (params, metrics of scalars)
    act: Callable  # (params, hyper, obs[B, S], key) -> action[B, A], for evaluation


def adam_init(params, lr):
    """Adam whose learning rate sits in its state: a traced ``lr`` never recompiles."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr).init(params)


_ADAM = optax.inject_hyperparams(optax.adam)(learning_rate=0.0)  # reads lr from the state


def adam_step(grads, opt_state, params):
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
    """True on updates period, 2·period, ... (``step`` counts the updates before this one)."""
    return (step + 1) % jnp.maximum(jnp.round(period).astype(jnp.int32), 1) == 0


def target_update(target, online, tau, do):
    """``(1 - τ) target + τ online`` where ``do``: soft with τ < 1, an exact copy with τ = 1."""
    return jax.tree_util.tree_map(lambda t, p: jnp.where(do, (1 - tau) * t + tau * p, t),
                                  target, online)


def first_critic(critic_params):
    return jax.tree_util.tree_map(lambda x: x[0], critic_params)


def normal_log_prob(x, mean, std):
    return jnp.sum(-0.5 * ((x - mean) / std) ** 2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi),
                   axis=-1)
