"""``make_train(config)``: the whole rollout-plus-update loop as pure, jittable functions.

``init(key, hyper)`` builds a ``TrainingState``; ``prefill(state)`` collects random-action
transitions; ``train_epoch(state) -> (state, metrics)`` runs ``steps_per_epoch`` vectorized env
steps, each followed by ``grad_updates_per_step`` gradient updates (a ``lax.scan`` inside a
``lax.scan``); ``evaluate(state)`` runs the deterministic evaluation; ``epoch`` is the two. The host loops only over epochs. ``hyper`` lives in the state
as traced arrays, so every function can be vmapped over runs for sweeps.
"""
import dataclasses
from typing import Any, Dict

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs import make as make_env
from envs.wrappers import VecEnv, VecEnvState, evaluate
from gnc_brax import gnc, normalizer, replay
from gnc_brax.config import (Hyper, Schedule, TrainConfig, resolve_action_cube,
                             resolve_episode_length, schedule)
from gnc_brax.losses import exploration_action, make_losses
from gnc_brax.networks import Networks, make_networks


@struct.dataclass
class TrainingState:
    policy_params: Any
    policy_opt_state: Any
    target_policy_params: Any  # td3/ddpg's target actor; SAC-family algos sample from the actor
    critic_params: Any  # leading axis: the critics
    target_critic_params: Any
    critic_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any
    normalizer: normalizer.NormalizerState
    replay: replay.ReplayState
    env_state: VecEnvState
    key: jax.Array
    env_steps: jax.Array  # int32, all envs together
    grad_steps: jax.Array  # int32
    epochs: jax.Array  # int32, finished epochs (= evaluations)
    nonfinite_updates: jax.Array  # int32, updates skipped for NaN/inf (--on_nonfinite skip)
    nonfinite_step: jax.Array  # int32, env step of the first NaN/inf, -1 if none (stop mode)
    nonfinite_what: jax.Array  # int32 bit mask of NONFINITE_QUANTITIES seen first
    hyper: Hyper
    seed_key: jax.Array  # PRNGKey(seed): evaluation keys derive from it (see eval_key)


EVAL_STREAM = 0xE7A1
NONFINITE_QUANTITIES = ("critic loss", "actor loss", "critic gradients", "actor gradients",
                        "parameters")


def describe_nonfinite(mask: int) -> str:
    return ", ".join(q for i, q in enumerate(NONFINITE_QUANTITIES) if mask & (1 << i))


def _all_finite(tree) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


# What a run learns; ``freeze_diverged`` keeps these as they were once a run has diverged.
LEARNED = ("policy_params", "policy_opt_state", "target_policy_params", "critic_params",
           "target_critic_params", "critic_opt_state", "log_alpha", "alpha_opt_state",
           "normalizer")


def freeze_diverged(start, state, stop: bool):
    """Marks non-finite parameters; under ``--on_nonfinite stop`` a run that has diverged (now
    or earlier) gets back the learned state it began the epoch with: it stops learning, and its
    evaluations are of its last finite parameters. A single run stops on the host; in a
    vmapped sweep the other runs go on."""
    params_ok = _all_finite((state.policy_params, state.critic_params))
    first = (~params_ok) & (state.nonfinite_step < 0)
    state = state.replace(
        nonfinite_step=jnp.where(first, state.env_steps, state.nonfinite_step),
        nonfinite_what=jnp.where(first, 1 << 4, state.nonfinite_what))
    if not stop:
        return state
    diverged = state.nonfinite_step >= 0
    return state.replace(**{k: jax.tree_util.tree_map(
        lambda old, new: jnp.where(diverged, old, new), getattr(start, k), getattr(state, k))
        for k in LEARNED})


def eval_key(seed_key: jax.Array, epoch: int) -> jax.Array:
    """The key of the evaluation after ``epoch`` epochs (1-based): a run's evaluations can be
    replayed from its seed alone, e.g. by ``train.py --eval``."""
    return jax.random.fold_in(jax.random.fold_in(seed_key, EVAL_STREAM), epoch)


def soft_update(target, params, tau):
    return jax.tree_util.tree_map(lambda t, p: t + tau * (p - t), target, params)


def _adam_with_lr(lr):
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


# The update rule is static; the learning rate is read from the optimizer state, where init puts
# the traced value of ``hyper``.
_ADAM = _adam_with_lr(0.0)


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    schedule: Schedule
    networks: Networks
    env: Any
    venv: VecEnv
    episode_length: int
    obs_size: int
    init: Any
    prefill: Any
    epoch: Any  # train_epoch then evaluate, one function
    redraw_starts: Any  # (state) -> state: the start states of the next epoch's episodes
    train_epoch: Any  # (state) -> (state, metrics): env steps and updates
    evaluate: Any  # (state) -> metrics of the deterministic evaluation
    policy_fn: Any  # (state, obs) -> deterministic action
    sgd_step: Any  # (state, key) -> (state, metrics): one gradient update, for tests
    trace_counts: Dict[str, int]


def replay_shards(config: TrainConfig) -> int:
    """``--replay_shards``, else the data-parallel device count (``--devices``; 0: all)."""
    if config.replay_shards is not None:
        return config.replay_shards
    if config.devices == 0:
        from gnc_brax.distributed import device_count
        return device_count()
    return config.devices


def make_train(config: TrainConfig, env=None) -> Trainer:
    sched = schedule(config)
    env = env if env is not None else make_env(config.env)
    episode_length = resolve_episode_length(config)
    venv = VecEnv(env, config.num_envs, episode_length)
    obs_size = int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
    action_size = env.action_size
    networks = make_networks(
        obs_size, action_size, hidden_size=config.hidden_size,
        critic_layers=config.critic_layers, policy_layers=config.policy_layers,
        num_critics=config.num_critics, action_cube=resolve_action_cube(config),
        q_relu=config.q_relu, layer_norm=config.layer_norm, squash=config.policy == "tanh")
    critic_loss, actor_loss, alpha_loss = make_losses(config, networks)
    norm_on = config.normalize_obs
    shards = replay_shards(config)  # one replay ring per data-parallel device
    trace_counts = {"epoch": 0, "prefill": 0, "init": 0, "evaluate": 0}

    def init(key, hyper: Hyper) -> TrainingState:
        """``key`` is ``PRNGKey(seed)``."""
        trace_counts["init"] += 1
        seed_key = key
        k_policy, k_critic, k_env, key = jax.random.split(key, 4)
        policy_params = networks.policy_init(k_policy)
        critic_params = networks.critic_init(k_critic)
        log_alpha = jnp.log(hyper.alpha)

        def opt_init(params, lr):
            return _adam_with_lr(lr).init(params)

        return TrainingState(
            policy_params=policy_params,
            policy_opt_state=opt_init(policy_params, hyper.lr_actor),
            target_policy_params=policy_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            critic_opt_state=opt_init(critic_params, hyper.lr_critic),
            log_alpha=log_alpha,
            alpha_opt_state=opt_init(log_alpha, hyper.lr_alpha),
            normalizer=normalizer.init(obs_size),
            replay=replay.init(sched.buffer_capacity, obs_size, action_size),
            env_state=venv.reset(k_env),
            key=key,
            env_steps=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
            epochs=jnp.zeros((), jnp.int32),
            nonfinite_updates=jnp.zeros((), jnp.int32),
            nonfinite_step=jnp.full((), -1, jnp.int32),
            nonfinite_what=jnp.zeros((), jnp.int32),
            hyper=hyper,
            seed_key=seed_key)

    def collect(state: TrainingState, action, env_key=None):
        env_state, tr, done, ep_return = venv.step(state.env_state, action)
        norm = normalizer.update(state.normalizer, tr.obs) if norm_on else state.normalizer
        state = state.replace(env_state=env_state, replay=replay.insert(state.replay, tr, shards),
                              normalizer=norm, env_steps=state.env_steps + config.num_envs)
        finished = (jnp.sum(jnp.where(done, ep_return, 0.0)), jnp.sum(done.astype(jnp.float32)))
        return state, finished

    def prefill(state: TrainingState) -> TrainingState:
        trace_counts["prefill"] += 1

        def one(state, _):
            key, k = jax.random.split(state.key)
            action = jax.random.uniform(k, (config.num_envs, action_size), minval=-1, maxval=1)
            state, _ = collect(state.replace(key=key), action)
            return state, None

        return jax.lax.scan(one, state, None, length=sched.prefill_steps)[0]

    def alpha_of(state):
        return jnp.exp(state.log_alpha) if config.learn_alpha else state.hyper.alpha

    def normalized(state: TrainingState, batch):
        return batch.replace(obs=normalizer.apply(state.normalizer, batch.obs, norm_on),
                             next_obs=normalizer.apply(state.normalizer, batch.next_obs, norm_on))

    def sgd_step(state: TrainingState, key):
        """One update on a freshly sampled batch (the epoch samples all of a step's batches at
        once instead; tests use this)."""
        k_sample, k_update = jax.random.split(key)
        batch = replay.sample(state.replay, k_sample, config.batch_size, shards)
        return update(state, (normalized(state, batch), k_update))

    def update(state: TrainingState, batch_and_key):
        batch, key = batch_and_key
        k_critic, k_actor = jax.random.split(key)
        hyper = state.hyper
        alpha = alpha_of(state)
        next_policy = state.target_policy_params if config.deterministic else state.policy_params
        c_loss, c_grads = jax.value_and_grad(critic_loss)(
            state.critic_params, state.target_critic_params, next_policy, alpha, hyper,
            batch, k_critic)
        c_updates, critic_opt_state = _ADAM.update(c_grads, state.critic_opt_state)
        critic_params = optax.apply_updates(state.critic_params, c_updates)
        # The SAC family's actor reads the critic from before this step's critic update (as
        # Brax's SAC does); td3/ddpg's reads the updated one, as their reference code does.
        (a_loss, log_prob), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.policy_params, critic_params if config.deterministic else state.critic_params,
            alpha, hyper, batch.obs, k_actor)
        a_updates, policy_opt_state = _ADAM.update(a_grads, state.policy_opt_state)
        policy_params = optax.apply_updates(state.policy_params, a_updates)
        log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
        if config.learn_alpha:
            al_grad = jax.grad(alpha_loss)(state.log_alpha, log_prob)
            al_updates, alpha_opt_state = _ADAM.update(al_grad, state.alpha_opt_state)
            log_alpha = optax.apply_updates(state.log_alpha, al_updates)
        target = soft_update(state.target_critic_params, critic_params, hyper.tau)
        target_policy = state.target_policy_params
        if config.deterministic:
            target_policy = soft_update(target_policy, policy_params, hyper.tau_actor)
        if config.algo == "td3":
            # Delayed updates: the actor and both targets move every policy_delay-th step.
            now = (state.grad_steps + 1) % config.policy_delay == 0
            keep = lambda new, old: jax.tree_util.tree_map(
                lambda n, o: jnp.where(now, n, o), new, old)
            policy_params = keep(policy_params, state.policy_params)
            policy_opt_state = keep(policy_opt_state, state.policy_opt_state)
            target = keep(target, state.target_critic_params)
            target_policy = keep(target_policy, state.target_policy_params)
        new = state.replace(policy_params=policy_params, policy_opt_state=policy_opt_state,
                            target_policy_params=target_policy,
                            critic_params=critic_params, target_critic_params=target,
                            critic_opt_state=critic_opt_state, log_alpha=log_alpha,
                            alpha_opt_state=alpha_opt_state, grad_steps=state.grad_steps + 1)
        if config.on_nonfinite == "skip":  # skipping needs every update's gradients checked
            checks = jnp.stack([jnp.isfinite(c_loss), jnp.isfinite(a_loss),
                                _all_finite(c_grads), _all_finite(a_grads)])
        else:  # stopping needs only detection: a bad gradient reaches the parameters, which
            # the epoch checks; the losses here give the env step of the usual case at once
            checks = jnp.stack([jnp.isfinite(c_loss), jnp.isfinite(a_loss)])
        finite = jnp.all(checks)
        mask = jnp.sum(jnp.where(checks, 0, 2 ** jnp.arange(checks.shape[0]))).astype(jnp.int32)
        if config.on_nonfinite == "skip":
            # Keep the old parameters and optimizer states; only the step counter moves.
            state = jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, state)
            state = state.replace(grad_steps=new.grad_steps,
                                  nonfinite_updates=state.nonfinite_updates + (~finite))
        else:
            first = (~finite) & (state.nonfinite_step < 0)
            state = new.replace(
                nonfinite_step=jnp.where(first, state.env_steps, state.nonfinite_step),
                nonfinite_what=jnp.where(first, mask, state.nonfinite_what))
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "entropy": -jnp.mean(log_prob)}
        return state, metrics

    def train_step(state: TrainingState, _):
        key, k_act, k_sgd = jax.random.split(state.key, 3)
        obs = normalizer.apply(state.normalizer, state.env_state.core.obs, norm_on)
        if config.deterministic:
            action = exploration_action(networks.deterministic(state.policy_params, obs), k_act,
                                        state.hyper.expl_noise)
        else:
            action, _ = networks.sample(state.policy_params, obs, k_act)
        state, finished = collect(state.replace(key=key), action)
        k_sample, k_updates = jax.random.split(k_sgd)
        batches = normalized(state, replay.sample_many(
            state.replay, k_sample, config.grad_updates_per_step, config.batch_size, shards))
        state, metrics = jax.lax.scan(
            update, state, (batches, jax.random.split(k_updates, config.grad_updates_per_step)))
        metrics = jax.tree_util.tree_map(jnp.nanmean, metrics)  # skipped NaN updates left out
        return state, (metrics, finished)

    def policy_fn(state: TrainingState, obs):
        return networks.deterministic(state.policy_params,
                                      normalizer.apply(state.normalizer, obs, norm_on))

    def diagnostics(state: TrainingState, key):
        """Mean Q and mean ‖∇_a Q‖ of the first critic on a replay batch."""
        batch = replay.sample(state.replay, key, config.batch_size, shards)
        obs = normalizer.apply(state.normalizer, batch.obs, norm_on)
        first = jax.tree_util.tree_map(lambda x: x[0], state.critic_params)
        q, grad = gnc.action_gradient(networks.critic_apply_one, first, obs, batch.action)
        return {"q_mean": jnp.mean(q), "grad_a_q_norm": jnp.mean(gnc.safe_norm(grad))}

    def train_epoch(state: TrainingState):
        """The epoch's env steps and updates, without the evaluation (a program of its own, so
        the two compile side by side and training starts before the evaluation is ready)."""
        trace_counts["epoch"] += 1
        start = state
        state, (metrics, finished) = jax.lax.scan(train_step, state, None,
                                                  length=sched.steps_per_epoch)
        state = freeze_diverged(start, state, config.on_nonfinite == "stop")
        out = jax.tree_util.tree_map(jnp.nanmean, metrics)  # skipped NaN updates left out
        count = jnp.sum(finished[1])
        out["train_episodes"] = count
        out["train_return"] = jnp.where(count > 0, jnp.sum(finished[0]) / jnp.maximum(count, 1),
                                        jnp.nan)
        key, k_diag = jax.random.split(state.key)
        epochs = state.epochs + 1
        out.update(alpha=alpha_of(state), env_steps=state.env_steps, grad_steps=state.grad_steps)
        out.update(diagnostics(state, k_diag))
        out["epoch"] = epochs
        out.update(nonfinite_updates=state.nonfinite_updates,
                   nonfinite_step=state.nonfinite_step, nonfinite_what=state.nonfinite_what)
        return state.replace(key=key, epochs=epochs), out

    def evaluate_policy(state: TrainingState):
        """The evaluation after the epoch ``state.epochs``: deterministic episodes from keys
        derived from the seed alone."""
        trace_counts["evaluate"] += 1
        returns, lengths = evaluate(env, lambda o: policy_fn(state, o),
                                    eval_key(state.seed_key, state.epochs),
                                    config.num_eval_envs, episode_length)
        return {"eval_return": jnp.mean(returns), "eval_return_std": jnp.std(returns),
                "eval_length": jnp.mean(lengths)}

    def redraw_starts(state: TrainingState) -> TrainingState:
        """Fresh start states for the coming epoch (its own small program: the reset it holds
        would otherwise add to the training epoch's compile)."""
        return state.replace(env_state=venv.redraw_starts(
            state.env_state, venv.redraw_key(state.seed_key, state.epochs + 1)))

    def epoch(state: TrainingState):
        """``redraw_starts``, ``train_epoch`` and ``evaluate_policy`` as one function (sweeps
        vmap it)."""
        state, out = train_epoch(redraw_starts(state))
        return state, {**out, **evaluate_policy(state)}

    return Trainer(config=config, schedule=sched, networks=networks, env=env, venv=venv,
                   episode_length=episode_length, obs_size=obs_size, init=init, prefill=prefill,
                   epoch=epoch, redraw_starts=redraw_starts, train_epoch=train_epoch,
                   evaluate=evaluate_policy,
                   policy_fn=policy_fn, sgd_step=sgd_step,
                   trace_counts=trace_counts)
