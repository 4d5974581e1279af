"""Datasets from our own policies, collected by the vectorized MJX envs:

    python -m gnc_brax.datasets make --env hopper --kind all --size 1e6 --out datasets

One online run (SAC unless ``--algo`` says otherwise; every ``train.py`` flag is accepted)
trains the policies: ``expert`` is the policy of its best-evaluated epoch (refused, exit 2, when
that is no better than uniform random actions: such a policy is no expert), ``medium`` the policy
of the epoch whose
evaluation is closest to a third of the way from the random to the expert return (up to the first
epoch that crosses it), ``medium-replay`` the replay buffer's contents at that epoch,
``medium-expert`` the medium and expert datasets together; ``random`` takes uniform actions.
Medium and expert act stochastically, as D4RL's do. Every env draws fresh start states once per
episode length (``VecEnv.redraw_starts``). Streams are stored env by env, so every
episode is contiguous; a stream cut by the collection ends in a timeout (its next_observation is
the true one, so bootstrapping from it is right).
"""
import dataclasses
import time
from typing import Dict, List, Optional

import jax
import numpy as np

from envs import get_spec, make as make_env
from envs.wrappers import VecEnv
from gnc_brax.acting import collect
from gnc_brax.types import Transition
from gnc_brax.records import datasets
from gnc_brax import normalizer
from gnc_brax.config import ConfigError, make_hyper, resolve_episode_length
from gnc_brax.records.datasets import Dataset
from gnc_brax.loop import make_train
from gnc_brax.records.provenance import device_description, versions
from gnc_brax.run.runner import cpu_hint

TRAINED_KINDS = ("medium", "medium-replay", "expert", "medium-expert")


def uniform_actions(action_size: int):
    return lambda params, obs, key: jax.random.uniform(key, (obs.shape[0], action_size),
                                                       minval=-1.0, maxval=1.0)


def as_dataset(rows: Transition, size: Optional[int], metadata: Dict[str, object]) -> Dataset:
    """Time-major rows [T, n, ...] to env-major transitions, cut to ``size``; every stream ends
    in a terminal or a timeout."""
    rows = jax.device_get(rows)
    steps, n = rows.reward.shape[:2]
    flat = jax.tree_util.tree_map(
        lambda x: np.asarray(x).swapaxes(0, 1).reshape((steps * n,) + x.shape[2:]), rows)
    size = steps * n if size is None else min(size, steps * n)
    flat = jax.tree_util.tree_map(lambda x: x[:size], flat)
    terminals = flat.terminated > 0
    timeouts = flat.truncated > 0
    ends = np.unique(np.minimum(np.arange(1, n + 1) * steps, size) - 1)
    timeouts[ends] |= ~terminals[ends]
    return Dataset(observations=flat.obs, actions=flat.action, rewards=flat.reward,
                   next_observations=flat.next_obs, terminals=terminals, timeouts=timeouts,
                   metadata=metadata)


def choose_expert(returns, random_return: float) -> int:
    """The epoch with the best evaluation; refused unless it beats uniform random actions."""
    best = int(np.nanargmax(returns)) if np.isfinite(returns).any() else 0
    if not returns[best] > random_return:
        raise ConfigError(f"the online run's best eval return {returns[best]:.2f} (epoch "
                          f"{best + 1}) is not above the random return {random_return:.2f}: no "
                          f"policy to label expert; train longer (--num_timesteps)")
    return best


def choose_medium(returns, random_return: float, expert_return: float, fraction: float) -> int:
    """The epoch closest to ``random + fraction (expert - random)``, among those up to the first
    that reaches it."""
    target = random_return + fraction * (expert_return - random_return)
    returns = np.asarray(returns, np.float64)
    reached = np.flatnonzero(returns >= target)
    last = reached[0] if len(reached) else len(returns) - 1
    return int(np.argmin(np.abs(returns[:last + 1] - target)))


class ReplayHistory:
    """Every row the online run writes to its replay ring, copied to the host epoch by epoch, so
    the ring's contents at any past epoch can be rebuilt after the run."""

    def __init__(self, capacity: int, num_envs: int):
        self.capacity, self.num_envs = capacity, num_envs
        self.chunks: List[Transition] = []
        self.rows = 0
        self._take = jax.jit(lambda data, idx: jax.tree_util.tree_map(lambda x: x[idx], data))

    def add(self, replay, env_steps: int) -> None:
        new = env_steps - self.rows
        if new > self.capacity:
            raise ConfigError(f"an epoch writes {new} rows to a replay ring of {self.capacity}; "
                              f"raise --buffer_size or --num_evals for medium-replay")
        idx = np.arange(self.rows, env_steps) % self.capacity
        self.chunks.append(jax.device_get(self._take(replay.data, idx)))
        self.rows = env_steps

    def at(self, env_steps: int) -> Transition:
        """The ring's rows after ``env_steps`` env steps, time-major [T, num_envs, ...]."""
        rows = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *self.chunks)
        start = max(0, env_steps - self.capacity)
        return jax.tree_util.tree_map(
            lambda x: x[start:env_steps].reshape((-1, self.num_envs) + x.shape[1:]), rows)


COLLECT_ENVS = 256


def whole_episode_envs(size: int, episode_length: int, given, print_fn) -> int:
    """Collecting envs: ``given``, else as many as leave each env whole episodes of the
    ``size`` rows (at most COLLECT_ENVS); a given count that cuts every episode short is said."""
    whole = max(1, size // episode_length)
    if given is None:
        return min(COLLECT_ENVS, whole)
    steps = -(-size // given)
    if steps < episode_length:
        print_fn(f"note: {given} collecting envs take {steps} steps each for {size} rows, less "
                 f"than one episode ({episode_length} steps): the dataset holds fragments and "
                 f"no policy return; --collect_envs {whole} gives whole episodes")
    return given


def finished_return(first_returns) -> tuple:
    """(mean return of the episodes that finished, how many finished); NaN where none did."""
    first = np.asarray(first_returns, np.float64)
    done = np.isfinite(first)
    return (float(first[done].mean()) if done.any() else float("nan")), int(done.sum())


def policy_words(meta: dict) -> str:
    """The policy's return as a dataset's line says it: over finished episodes only."""
    n = meta.get("policy_episodes")
    if n == 0:
        return "policy return unknown (no episode finished within the rows)"
    over = f" over {n} finished episodes" if n is not None else ""
    return f"policy return {meta['policy_return']:.2f}{over}"


def env_version(env_name: str, episode_length: int) -> str:
    import importlib.metadata as md
    return (f"{env_name} (brax {md.version('brax')}, mujoco-mjx {md.version('mujoco-mjx')}, "
            f"episode {episode_length})")


def train_behaviour(config, hyper: dict, env, key, keep_replay: bool, print_fn):
    """The online run whose policies the trained kinds collect with: -> (trainer, each
    epoch's (agent, normalizer, hyper) on the host, eval returns, env steps, and with
    ``keep_replay`` the replay buffer's history)."""
    trainer = make_train(config, env)
    history = (ReplayHistory(trainer.schedule.buffer_capacity, config.num_envs)
               if keep_replay else None)
    t0 = time.perf_counter()
    print_fn(f"training the behaviour policy ({config.algo}, {config.num_evals} epochs): "
             f"compiling its programs")
    state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(key, make_hyper(config.algo, hyper)))
    epoch = jax.jit(trainer.epoch)
    if history:
        history.add(state.replay, int(state.env_steps))
    snapshots, returns, env_steps = [], [], []
    for e in range(1, config.num_evals + 1):
        state, metrics = epoch(state)
        returns.append(float(metrics["eval_return"]))
        env_steps.append(int(metrics["env_steps"]))
        snapshots.append(jax.device_get((state.agent, state.normalizer, state.hyper)))
        if history:
            history.add(state.replay, env_steps[-1])
        print_fn(f"[{e}/{config.num_evals}] {config.algo} on {config.env}: "
                 f"{env_steps[-1]} env steps, eval return {returns[-1]:.2f} "
                 f"({time.perf_counter() - t0:.0f}s)")
    return trainer, snapshots, returns, env_steps, history


def base_record(config, hyper: dict, episode_length: int, collect_envs: int,
                medium_fraction: float, command: str) -> dict:
    """What every dataset of one ``make`` records of how it was made."""
    return dict(env=config.env, env_version=env_version(config.env, episode_length),
                episode_length=episode_length, seed=config.seed, command=command,
                medium_fraction=medium_fraction, collect_envs=collect_envs,
                train_config=dataclasses.asdict(config), train_hyper=dict(hyper),
                versions=versions(), device=device_description())


def make_datasets(config, hyper: dict, kinds: List[str], size: int, collect_envs: int,
                  medium_fraction: float, print_fn=print,
                  command: str = "python -m gnc_brax.datasets make") -> Dict[str, Dataset]:
    """The datasets of ``kinds``, from one online run of ``config`` when a kind needs one.
    Each one's record names what remakes it: the command, the online run's settings, the
    versions and the device (bitwise only on the same machine and versions)."""
    cpu_hint(get_spec(config.env), print_fn, max(config.num_envs, collect_envs or 0))
    env = make_env(config.env)
    episode_length = resolve_episode_length(config)
    collect_envs = whole_episode_envs(size, episode_length, collect_envs, print_fn)
    venv = VecEnv(env, collect_envs, episode_length)
    key = jax.random.PRNGKey(config.seed)
    k_random, k_train, k_medium, k_expert = jax.random.split(key, 4)
    steps = -(-size // collect_envs)
    collect_fn = jax.jit(lambda act, params, key, n: collect(venv, act, params, key, n),
                         static_argnums=(0, 3))
    base = base_record(config, hyper, episode_length, collect_envs, medium_fraction, command)

    # The random reference: first episodes of uniform actions (all of them end in time).
    t0 = time.perf_counter()
    print_fn(f"collecting uniform random actions in {collect_envs} envs (compiling first)")
    random_rows, random_returns = collect_fn(uniform_actions(env.action_size), None, k_random,
                                             max(steps, episode_length))
    print_fn(f"collected in {time.perf_counter() - t0:.1f}s")
    random_return, random_episodes = finished_return(random_returns)  # all ran one whole
    made = {}
    if "random" in kinds:
        made["random"] = as_dataset(random_rows, size, dict(
            base, kind="random", policy="uniform random actions", policy_return=random_return,
            policy_episodes=random_episodes))
    if not set(kinds) & set(TRAINED_KINDS):
        for data in made.values():
            data.metadata.update(ref_random_return=random_return,
                                 ref_expert_return=float("nan"))
        return made

    trainer, snapshots, returns, env_steps, history = train_behaviour(
        config, hyper, env, k_train, "medium-replay" in kinds, print_fn)
    expert = choose_expert(returns, random_return)
    expert_return = returns[expert]
    medium = choose_medium(returns, random_return, expert_return, medium_fraction)
    print_fn(f"random {random_return:.2f}, expert {expert_return:.2f} (epoch "
             f"{expert + 1}), medium {returns[medium]:.2f} (epoch {medium + 1})")

    agent, norm_on = trainer.agent, config.normalize_obs

    def act(params, obs, key):
        """The behaviour policy of the run (stochastic, as D4RL's)."""
        agent_state, norm, hyper = params
        return agent.explore(agent_state, hyper, normalizer.apply(norm, obs, norm_on), key)

    def policy_dataset(kind, index, key):
        rows, first = collect_fn(act, snapshots[index], key, steps)
        policy_return, finished = finished_return(first)
        return as_dataset(rows, size, dict(
            base, kind=kind, policy=f"{config.algo} after {env_steps[index]} env steps "
                                    f"(epoch {index + 1} of {config.num_evals}), stochastic",
            policy_return=policy_return, policy_episodes=finished,
            policy_eval_return=returns[index]))

    if {"medium", "medium-expert"} & set(kinds):
        made["medium"] = policy_dataset("medium", medium, k_medium)
    if {"expert", "medium-expert"} & set(kinds):
        made["expert"] = policy_dataset("expert", expert, k_expert)
    if "medium-expert" in kinds:
        parts = [made["medium"], made["expert"]]
        made["medium-expert"] = datasets.concatenate(parts, dict(
            base, kind="medium-expert", policy="medium + expert datasets",
            policy_return=float(np.mean([p.metadata["policy_return"] for p in parts]))))
    if "medium-replay" in kinds:
        made["medium-replay"] = as_dataset(history.at(env_steps[medium]), None, dict(
            base, kind="medium-replay",
            policy=f"replay buffer of {config.algo} up to {env_steps[medium]} env steps",
            policy_return=returns[medium]))
    for data in made.values():
        data.metadata.update(ref_random_return=random_return, ref_expert_return=expert_return,
                             train_algo=config.algo)
    return {k: made[k] for k in kinds}
