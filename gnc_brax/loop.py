"""``make_train(config)``: the whole rollout-plus-update loop as pure, jittable functions, for
any online agent (``gnc_brax.agents``): the loop knows no algorithm by name.

``init(key, hyper)`` builds a ``TrainingState``; ``prefill(state)`` collects random-action
transitions; ``train_epoch(state) -> (state, metrics)`` runs ``steps_per_epoch`` vectorized env
steps, each followed by ``grad_updates_per_step`` agent updates (a ``lax.scan`` inside a
``lax.scan``); ``evaluate(state)`` runs the deterministic evaluation; ``epoch`` is the three
with the start-state redraw. The host loops only over epochs. ``hyper`` lives in the state as
traced arrays, so every function can be vmapped over runs for sweeps.
"""
import dataclasses
import functools
from typing import Any, Dict, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from envs import EnvSpec, make as make_env, on_impl, spec_for, warp
from envs.randomization import Physics
from envs.wrappers import START_SLOTS, VecEnv, VecEnvState
from gnc_brax import agents, mechanism, normalizer, replay
from gnc_brax.acting import eval_key, evaluate
from gnc_brax.agents.base import Agent
from gnc_brax.config import (Schedule, TrainConfig, resolve_action_cube, resolve_episode_length,
                             resolve_impl, schedule)
from gnc_brax.updates import (describe_nonfinite, freeze_diverged, guard, health_names,
                              record_nonfinite)
from gnc_brax import epoch_progress
from gnc_brax.distributed import device_count

EVAL_PHYSICS_STREAM = 0xE75E  # the evaluation envs' randomized physics: from the seed alone


@struct.dataclass
class TrainingState:
    agent: Any  # the agent's own state: networks, targets, optimizer states
    normalizer: normalizer.NormalizerState
    replay: replay.ReplayState
    env_state: VecEnvState
    key: jax.Array
    env_steps: jax.Array  # int32, all envs together
    grad_steps: jax.Array  # int32
    epochs: jax.Array  # int32, finished epochs (= evaluations)
    nonfinite_updates: jax.Array  # int32, updates skipped for NaN/inf (--on_nonfinite skip)
    nonfinite_step: jax.Array  # int32, env step of the first NaN/inf, -1 if none (stop mode)
    nonfinite_what: jax.Array  # int32 bit mask of ``Trainer.health_names`` seen first
    hyper: Any  # the agent family's ``Hyper``
    seed_key: jax.Array  # PRNGKey(seed): evaluation keys derive from it (see eval_key)


# What a run learns; ``freeze_diverged`` keeps these as they were once a run has diverged.
LEARNED = ("agent", "normalizer")


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    spec: Any  # the env's EnvSpec (envs.spec_for)
    schedule: Schedule
    agent: Agent
    networks: Any  # the agent's networks, where it has the shared ones (tests, tools)
    env: Any
    venv: VecEnv
    episode_length: int
    obs_size: int
    action_size: int
    health_names: Tuple[str, ...]  # the non-finite quantities, in the order of the mask's bits
    init: Any
    prefill: Any
    epoch: Any  # redraw_starts, train_epoch then evaluate, one function (sweeps vmap it)
    redraw_starts: Any  # (state) -> state: the start states of the next epoch's episodes
    train_epoch: Any  # (state) -> (state, metrics): env steps and updates
    evaluate: Any  # (state) -> metrics of the deterministic evaluation
    policy_fn: Any  # (state, obs) -> deterministic action
    saved: Any  # (state) -> what params.msgpack keeps: the agent's parts and the normalizer
    sgd_step: Any  # (state, key) -> (state, metrics): one gradient update, for tests
    trace_counts: Dict[str, int]
    eval_env: Any = None  # where the evaluations run (``env`` unless the user gave another)
    eval_physics: Any = None  # the evaluation envs' randomized physics, or None
    given: Dict[str, str] = dataclasses.field(default_factory=dict)  # the user's objects' names
    impl: str = "jax"  # MJX's implementation the envs step on (--impl, resolved)
    runs: int = 1  # the runs one vmapped call of its programs may hold (Warp's buffers)
    remake: Any = None  # (runs=) -> this trainer for that many vmapped runs

    def describe_nonfinite(self, mask: int) -> str:
        return describe_nonfinite(mask, self.health_names)

    def for_runs(self, runs: int) -> "Trainer":
        """This trainer for a sweep of ``runs`` vmapped runs: itself on JAX's implementation,
        rebuilt with Warp's buffers sized for them on Warp's."""
        return self if self.impl == "jax" or runs <= self.runs else self.remake(runs=runs)


def replay_shards(config: TrainConfig) -> int:
    """``--replay_shards``, else the data-parallel device count (``--devices``; 0: all)."""
    if config.replay_shards is not None:
        return config.replay_shards
    if config.devices == 0:
        return device_count()
    return config.devices


def given_parts(eval_env, randomization_fn) -> Dict[str, str]:
    """What config.json records of a run's ``eval_env`` and ``randomization_fn`` (a resume must
    be given the same again; they are code, not settings)."""
    out = {}
    if eval_env:
        out["eval_env"] = f"{type(eval_env).__module__}.{type(eval_env).__qualname__}"
    if randomization_fn is not None:
        out["randomization_fn"] = (f"{getattr(randomization_fn, '__module__', '?')}:"
                                   f"{getattr(randomization_fn, '__qualname__', '?')}")
    return out


def make_train(config: TrainConfig, env=None, eval_env=None, randomization_fn=None,
               runs: int = 1) -> Trainer:
    """``env``: the run's ``EnvSpec`` (a request's: a user's object travels in it), or an env
    object built for ``config.env``, or None (the registry's ``config.env``). ``eval_env``: the
    env the evaluations run in (default ``env``); ``randomization_fn(sys,
    rng) -> (sys, in_axes)``: each training and evaluation env its own physics, drawn from the
    seed (``envs.randomization``); ``runs``: how many runs a sweep vmaps this trainer over (Warp
    sizes its buffers for them; ``Trainer.for_runs``)."""
    schedule(config)  # its refusals come before the env is built
    given_env, given_eval_env = env, eval_env
    spec = spec_for(config.env, env)
    impl = resolve_impl(config, spec)
    # Warp's shared buffers hold every world of the largest vmapped call: the reset of the
    # envs and their start slots (VecEnv), or the evaluation, times the runs of a sweep.
    worlds = runs * max(config.num_envs * (1 + START_SLOTS), config.num_eval_envs)
    env = (make_env(spec, impl=impl, worlds=worlds) if env is None or isinstance(env, EnvSpec)
           else on_impl(env, config.env, impl, worlds))
    eval_env = env if eval_env is None else on_impl(eval_env, config.env, impl, worlds)
    physics = eval_physics = None
    if randomization_fn is not None:
        physics = Physics(env, randomization_fn, config.num_envs)
        eval_physics = Physics(eval_env, randomization_fn, config.num_eval_envs)
    obs_size = int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
    action_size = env.action_size
    eval_obs = int(jax.eval_shape(eval_env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
    if (eval_obs, eval_env.action_size) != (obs_size, action_size):
        raise ValueError(f"eval_env: observations {eval_obs} and actions "
                         f"{eval_env.action_size}, the training env's {obs_size} and "
                         f"{action_size}")
    resolved = dataclasses.replace(config, action_cube=resolve_action_cube(config, spec))
    agent = agents.family(config.algo).make(config.algo, resolved, obs_size, action_size)
    steps = OnlineSteps(config, agent, VecEnv(env, config.num_envs,
                                              resolve_episode_length(config, spec),
                                              physics=physics),
                        eval_env, eval_physics, obs_size, action_size)
    return Trainer(config=config, spec=spec, schedule=steps.sched, agent=agent,
                   networks=agent.extra.get("networks"), env=env, venv=steps.venv,
                   episode_length=steps.episode_length, obs_size=obs_size,
                   action_size=action_size, health_names=steps.names, init=steps.init,
                   prefill=steps.prefill, epoch=steps.epoch, redraw_starts=steps.redraw_starts,
                   train_epoch=steps.train_epoch, evaluate=steps.evaluate_policy,
                   policy_fn=steps.policy_fn, saved=steps.saved, sgd_step=steps.sgd_step,
                   trace_counts=steps.trace_counts, eval_env=eval_env,
                   eval_physics=eval_physics, given=given_parts(eval_env is not env and eval_env,
                                                                randomization_fn),
                   impl=impl, runs=runs,
                   remake=functools.partial(make_train, config, given_env, given_eval_env,
                                            randomization_fn))


class OnlineSteps:
    """The pure functions of one online run, closed over its settings, agent and envs: the
    ``Trainer``'s programs and the steps they are made of. (A plain class: jit hashes its bound
    methods by the object's identity.)"""

    def __init__(self, config: TrainConfig, agent: Agent, venv: VecEnv, eval_env, eval_physics,
                 obs_size: int, action_size: int):
        self.config, self.agent, self.venv = config, agent, venv
        self.eval_env, self.eval_physics = eval_env, eval_physics
        self.obs_size, self.action_size = obs_size, action_size
        self.sched = schedule(config)
        self.episode_length = venv.episode_length
        self.names = health_names(*agent.health)
        self.norm_on = config.normalize_obs
        self.skip = config.on_nonfinite == "skip"
        self.shards = replay_shards(config)  # one replay ring per data-parallel device
        self.trace_counts = {"epoch": 0, "prefill": 0, "init": 0, "evaluate": 0}
        self.measures_mechanism = config.mechanism_metrics and agent.critics is not None
        self.eval_on_warp = warp.physics_of(eval_env) is not None
        self.reports_progress = epoch_progress.wanted(jax.default_backend(), jax.process_count())

    def init(self, key, hyper) -> TrainingState:
        """``key`` is ``PRNGKey(seed)``; the agent's keys are the first two of its 4-way split."""
        self.trace_counts["init"] += 1
        _, _, k_env, k_run = jax.random.split(key, 4)
        return TrainingState(
            agent=self.agent.init(key, hyper),
            normalizer=normalizer.init(self.obs_size),
            replay=replay.init(self.sched.buffer_capacity, self.obs_size, self.action_size),
            env_state=self.venv.reset(k_env),
            key=k_run,
            env_steps=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
            epochs=jnp.zeros((), jnp.int32),
            nonfinite_updates=jnp.zeros((), jnp.int32),
            nonfinite_step=jnp.full((), -1, jnp.int32),
            nonfinite_what=jnp.zeros((), jnp.int32),
            hyper=hyper,
            seed_key=key)

    def collect(self, state: TrainingState, action):
        env_state, tr, done, ep_return = self.venv.step(state.env_state, action)
        norm = (normalizer.update(state.normalizer, tr.obs) if self.norm_on
                else state.normalizer)
        state = state.replace(env_state=env_state,
                              replay=replay.insert(state.replay, tr, self.shards),
                              normalizer=norm, env_steps=state.env_steps + self.config.num_envs)
        finished = (jnp.sum(jnp.where(done, ep_return, 0.0)), jnp.sum(done.astype(jnp.float32)))
        return state, finished

    def prefill(self, state: TrainingState) -> TrainingState:
        self.trace_counts["prefill"] += 1

        def one(state, _):
            key, k = jax.random.split(state.key)
            action = jax.random.uniform(k, (self.config.num_envs, self.action_size), minval=-1,
                                        maxval=1)
            state, _ = self.collect(state.replace(key=key), action)
            return state, None

        return jax.lax.scan(one, state, None, length=self.sched.prefill_steps)[0]

    def normalized(self, state: TrainingState, batch):
        apply = normalizer.apply
        return batch.replace(obs=apply(state.normalizer, batch.obs, self.norm_on),
                             next_obs=apply(state.normalizer, batch.next_obs, self.norm_on))

    def sgd_step(self, state: TrainingState, key):
        """One update on a freshly sampled batch (the epoch samples all of a step's batches at
        once instead; tests use this)."""
        k_sample, k_update = jax.random.split(key)
        batch = replay.sample(state.replay, k_sample, self.config.batch_size, self.shards)
        return self.update(state, (self.normalized(state, batch), k_update))

    def update(self, state: TrainingState, batch_and_key):
        batch, key = batch_and_key
        new, metrics, (losses, gradients) = self.agent.update(state.agent, state.hyper, batch,
                                                              key, state.grad_steps)
        new, finite, mask = guard(new, state.agent, losses, gradients, self.skip)
        state = state.replace(agent=new, grad_steps=state.grad_steps + 1)
        if self.skip:  # the old parameters and optimizer states are kept; the update is counted
            state = state.replace(nonfinite_updates=state.nonfinite_updates + (~finite))
        else:
            state = record_nonfinite(state, finite, mask, state.env_steps)
        return state, metrics

    def train_step(self, state: TrainingState, _):
        config = self.config
        key, k_act, k_sgd = jax.random.split(state.key, 3)
        obs = normalizer.apply(state.normalizer, state.env_state.core.obs, self.norm_on)
        action = self.agent.explore(state.agent, state.hyper, obs, k_act)
        state, finished = self.collect(state.replace(key=key), action)
        k_sample, k_updates = jax.random.split(k_sgd)
        batches = self.normalized(state, replay.sample_many(
            state.replay, k_sample, config.grad_updates_per_step, config.batch_size, self.shards))
        state, metrics = jax.lax.scan(
            self.update, state,
            (batches, jax.random.split(k_updates, config.grad_updates_per_step)))
        metrics = jax.tree_util.tree_map(jnp.nanmean, metrics)  # skipped NaN updates left out
        return state, (metrics, finished)

    def policy_fn(self, state: TrainingState, obs):
        return self.agent.act(state.agent, state.hyper,
                              normalizer.apply(state.normalizer, obs, self.norm_on), None)

    def diagnostics(self, state: TrainingState, key):
        if self.agent.diagnostics is None:
            return {}
        batch = replay.sample(state.replay, key, self.config.batch_size, self.shards)
        obs = normalizer.apply(state.normalizer, batch.obs, self.norm_on)
        out = self.agent.diagnostics(state.agent, obs, batch.action)
        critics = self.agent.critics
        if self.measures_mechanism:
            # At the policy's own actions (the replay's are older policies'); its own key, so
            # the batch above is the one it always was.
            action, _ = critics.policy(state.agent, state.hyper, obs,
                                       jax.random.fold_in(key, 1))
            out.update(mechanism.action_gradients(
                lambda o, a: critics.actor_q(state.agent, o, a), obs, action))
            out["reward_abs"] = jnp.mean(jnp.abs(state.hyper.reward_scale * batch.reward))
        return out

    def train_epoch(self, state: TrainingState):
        """The epoch's env steps and updates, without the evaluation (a program of its own, so
        the two compile side by side and training starts before the evaluation is ready)."""
        self.trace_counts["epoch"] += 1
        start = state
        state, (metrics, finished) = jax.lax.scan(*epoch_progress.scan_args(
            self.train_step, state, self.sched.steps_per_epoch, self.reports_progress))
        state = freeze_diverged(start, state, LEARNED, self.agent.saved(state.agent),
                                len(self.names) - 1, state.env_steps, stop=not self.skip)
        out = jax.tree_util.tree_map(jnp.nanmean, metrics)  # skipped NaN updates left out
        count = jnp.sum(finished[1])
        out["train_episodes"] = count
        out["train_return"] = jnp.where(count > 0, jnp.sum(finished[0]) / jnp.maximum(count, 1),
                                        jnp.nan)
        key, k_diag = jax.random.split(state.key)
        epochs = state.epochs + 1
        out.update(self.agent.report(state.agent, state.hyper))
        out.update(env_steps=state.env_steps, grad_steps=state.grad_steps)
        out.update(self.diagnostics(state, k_diag))
        out["epoch"] = epochs
        out.update(nonfinite_updates=state.nonfinite_updates,
                   nonfinite_step=state.nonfinite_step, nonfinite_what=state.nonfinite_what)
        if state.env_state.overflow is not None:
            out["physics_overflow"] = state.env_state.overflow
        return state.replace(key=key, epochs=epochs), out

    def evaluate_policy(self, state: TrainingState):
        """The evaluation after the epoch ``state.epochs``: deterministic episodes from keys
        derived from the seed alone."""
        self.trace_counts["evaluate"] += 1
        drawn = (None if self.eval_physics is None else self.eval_physics.draw(
            jax.random.fold_in(state.seed_key, EVAL_PHYSICS_STREAM)))  # the same every epoch
        policy = lambda o: self.policy_fn(state, o)
        key = eval_key(state.seed_key, state.epochs)
        lipschitz = None
        if self.measures_mechanism:
            # The network's Lipschitz estimate, in its own input's units: the raw observation's
            # would be the normalizer's 1/std in directions the envs never move (a constant
            # feature).
            network = lambda n: self.agent.act(state.agent, state.hyper, n, None)
            lipschitz = lambda o: mechanism.policy_lipschitz(network)(
                normalizer.apply(state.normalizer, o, self.norm_on))
        returns, lengths, *extra = evaluate(
            self.eval_env, policy, key, self.config.num_eval_envs, self.episode_length,
            self.eval_physics, drawn, lipschitz=lipschitz, report_overflow=self.eval_on_warp)
        out = {"eval_return": jnp.mean(returns), "eval_return_std": jnp.std(returns),
               "eval_length": jnp.mean(lengths)}
        extra = extra[0] if extra else {}
        if "physics_overflow" in extra:
            out["physics_overflow_eval"] = extra.pop("physics_overflow")
        if self.measures_mechanism:
            out.update(**extra, **self.value_episodes(
                state, jax.random.fold_in(key, mechanism.VALUE_STREAM), drawn))
        return out

    def value_episodes(self, state: TrainingState, key, drawn):
        """The critics' overestimation on episodes of the policy they evaluate
        (``mechanism.value_episodes``), in the evaluation envs, from the seed alone."""
        critics, hyper = self.agent.critics, state.hyper
        norm = lambda o: normalizer.apply(state.normalizer, o, self.norm_on)
        return mechanism.value_episodes(
            self.eval_env, lambda o, k: critics.policy(state.agent, hyper, norm(o), k),
            lambda o, a: critics.value(state.agent, norm(o), a), key,
            self.config.num_eval_envs, self.episode_length, hyper.gamma,
            critics.alpha(state.agent, hyper), hyper.reward_scale, self.eval_physics, drawn)

    def redraw_starts(self, state: TrainingState) -> TrainingState:
        """Fresh start states for the coming epoch (its own small program: the reset it holds
        would otherwise add to the training epoch's compile)."""
        return state.replace(env_state=self.venv.redraw_starts(
            state.env_state, self.venv.redraw_key(state.seed_key, state.epochs + 1)))

    def epoch(self, state: TrainingState):
        """``redraw_starts``, ``train_epoch`` and ``evaluate_policy`` as one function (sweeps
        vmap it)."""
        state, out = self.train_epoch(self.redraw_starts(state))
        return state, {**out, **self.evaluate_policy(state)}

    def saved(self, state: TrainingState) -> dict:
        return {**self.agent.saved(state.agent), "normalizer": state.normalizer}
