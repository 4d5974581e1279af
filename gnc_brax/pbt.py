"""Population-based training (Jaderberg et al. 2017) inside the compiled sweep.

Every ``every`` evaluations (never after the last) the sweep's members are ranked by their last
evaluation, best first (ties: the lower seed, then the earlier member; a diverged member, or a
non-finite evaluation, ranks last). Each member of the bottom quarter, and every diverged one,
takes the learning state of a member drawn from the healthy top quarter, and each explored value
(the ones ``--sweep`` names) becomes the donor's times a factor drawn from ``FACTORS``, clipped
to its flag's range. The draws come from ``(seed, exploit index)`` alone, so a resume redraws
nothing and a rerun draws the same.

What is copied: ``loop.LEARNED`` (networks, targets, optimizer states, α where learned, and the
observation normalizer the networks read through) and the donor's health flags. What is kept:
the member's replay buffer, envs, key and counters. Off-policy updates learn from any buffer, so
the copied networks train correctly on the recipient's own data; copying the buffer would move
the largest part of the state (1.9 GiB per humanoid member) at every exploit, and a shared one
would change the program; kept buffers also keep the population's data diverse. A diverged
member is the exception: the actions of its non-finite networks have filled its buffer and envs
with NaN, so it takes the donor's too (a second program, run only at such an exploit).

The exploit is one jitted gather along the run axis: nothing recompiles, whatever is drawn.
"""
import dataclasses
import functools
from typing import Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np

from gnc_brax.errors import ConfigError
from gnc_brax import distributed

FACTORS = (0.8, 1.25)
STREAM = 0x9B7  # the draws' own stream beside the seed and the exploit index
LEARNED = ("agent", "normalizer")  # = loop.LEARNED (loop imports envs; this module does not)


@dataclasses.dataclass(frozen=True)
class Plan:
    every: int  # evaluations between exploits
    names: Tuple[str, ...]  # the explored values: the swept ones
    ranges: Tuple  # each name's ``agents.base.Range``
    seed: int  # the sweep's --seed

    def due(self, epoch: int, num_epochs: int) -> bool:
        return epoch % self.every == 0 and epoch < num_epochs

    def index(self, epoch: int) -> int:
        return epoch // self.every  # 1 for the first exploit


def check(every: Optional[int], axes, num_runs: int, num_evals: int,
          runs_per_batch: Optional[int], algo: str, settings: Optional[dict] = None) -> None:
    """``--pbt_every`` (None: no population-based training) against the sweep it would drive:
    one line for a setting under which it would do nothing, or could not work."""
    if every is None:
        return
    from gnc_brax.config import hyper_fields  # lazy: flax
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ConfigError(f"--pbt_every must be a positive integer, got {every!r}")
    if not axes:
        raise ConfigError("--pbt explores the values that --sweep names: give at least one "
                          "(e.g. --sweep beta=0,0.02,0.05,0.1)")
    if num_runs < 4:
        raise ConfigError(f"--pbt needs a population of at least 4 members (its bottom quarter "
                          f"copies its top quarter); this sweep has {num_runs}")
    if every >= num_evals:
        fix = (f"give fewer than {num_evals}" if num_evals > 1 else
               "an exploit needs at least 2 evaluations: raise --num_evals")
        raise ConfigError(f"--pbt_every {every}: no exploit comes before the last of "
                          f"--num_evals {num_evals} evaluation{'s' if num_evals > 1 else ''}; "
                          f"{fix}")
    if runs_per_batch is not None and runs_per_batch < num_runs:
        raise ConfigError(f"--pbt trains its {num_runs} members at once: --runs_per_batch "
                          f"{runs_per_batch} would split the population")
    fields = hyper_fields([algo])
    for name, _ in axes:
        span = fields[name][0].metadata["range"]
        if (span.low, span.high) == (-np.inf, np.inf):
            raise ConfigError(f"--pbt can't move {name}: its range has no bounds to clip to")
        learned = fields[name][0].metadata.get("initial_with")
        if learned and (settings or {}).get(learned):
            raise ConfigError(f"--pbt can't move {name} under --{learned}: it is only the "
                              f"initial value there, the run learns its own")


def make_plan(every: int, axes, algo: str, seed: int):
    from gnc_brax.config import hyper_fields  # lazy: flax
    fields = hyper_fields([algo])
    names = tuple(n for n, _ in axes)
    return Plan(every, names, tuple(fields[n][0].metadata["range"] for n in names), seed)


def ranking(scores: Sequence[float], seeds: Sequence[int], healthy: Sequence[bool]) -> List[int]:
    """Member indices, best first."""
    def key(i):
        s = scores[i]
        ok = healthy[i] and s is not None and np.isfinite(s)
        return (0 if ok else 1, -s if ok else 0.0, seeds[i], i)
    return sorted(range(len(scores)), key=key)


def choose(plan: Plan, index: int, scores, seeds, healthy, values: Dict[str, np.ndarray]):
    """-> (source: each member's donor, itself where kept; new values; the recipients).
    ``values[name]``: every member's current value."""
    n = len(scores)
    quarter = n // 4
    order = ranking(scores, seeds, healthy)
    donors = [i for i in order[:quarter] if healthy[i]]
    recipients = sorted(set(order[n - quarter:]) | {i for i in range(n) if not healthy[i]})
    recipients = [i for i in recipients if i not in donors]
    source = np.arange(n)
    new = {k: np.array(v, np.float32) for k, v in values.items()}
    if not donors:  # every member diverged: nothing healthy to copy
        return source, new, []
    rng = np.random.default_rng([STREAM, plan.seed, index])
    for i in recipients:  # in member order: the draws are the same on every machine
        d = donors[int(rng.integers(len(donors)))]
        source[i] = d
        for name, span in zip(plan.names, plan.ranges):
            factor = FACTORS[int(rng.integers(len(FACTORS)))]
            new[name][i] = span.clip(float(values[name][d]) * factor)
    return source, new, recipients


@functools.partial(jax.jit, donate_argnums=0)
def exploit(state, source, values: Dict[str, jax.Array]):
    """Member ``i`` takes member ``source[i]``'s learning state and health flags, and its
    explored values become ``values``; the rest of the state (replay, envs, key, counters)
    is its own."""
    take = lambda tree: jax.tree_util.tree_map(lambda x: x[source], tree)
    return state.replace(**{f: take(getattr(state, f)) for f in LEARNED},
                         nonfinite_step=state.nonfinite_step[source],
                         nonfinite_what=state.nonfinite_what[source],
                         hyper=state.hyper.replace(**values))


@functools.partial(jax.jit, donate_argnums=0)
def exploit_with_data(state, source, values: Dict[str, jax.Array], data_source):
    """``exploit``, and member ``i`` takes member ``data_source[i]``'s replay buffer and
    envs (a diverged member's are NaN)."""
    take = lambda tree: jax.tree_util.tree_map(lambda x: x[data_source], tree)
    state = state.replace(replay=take(state.replay), env_state=take(state.env_state))
    return exploit.__wrapped__(state, source, values)


def make_between(plan: Plan, num_epochs: int):
    """The host loop's step between epochs (``sweeps.PopulationSweep.between``): each
    record's values, and the exploit where it is due, with a line saying who took whose
    state."""
    def between(state, epoch: int, chunk, records: List[dict], diverged: set):
        n = len(chunk)
        hyper = distributed.to_host({k: getattr(state.hyper, k) for k in plan.names})
        current = {k: np.asarray(v) for k, v in hyper.items()}  # every process the same
        fields = {r.name: {f"pbt_{k}": float(current[k][j]) for k in plan.names}
                  for j, r in enumerate(chunk)}
        if not plan.due(epoch, num_epochs):
            return state, fields, [], []
        k = plan.index(epoch)
        scores = [rec.get("eval_return") for rec in records]
        healthy = [r.name not in diverged for r in chunk]
        source, new, recipients = choose(plan, k, scores, [r.seed for r in chunk], healthy,
                                         {name: v[:n] for name, v in current.items()})
        if not recipients:
            return state, fields, [], [f"exploit {k} after epoch {epoch}: nothing healthy "
                                       f"to copy"]
        full_source = np.arange(len(current[plan.names[0]]))  # padding keeps its own
        full_source[:n] = source
        full = {name: np.concatenate([new[name], current[name][n:]]) for name in plan.names}
        rescued = [i for i in recipients if not healthy[i]]
        if rescued:
            data_source = np.arange(len(full_source))
            data_source[rescued] = source[rescued]
            state = exploit_with_data(state, full_source.astype(np.int32), full,
                                      data_source.astype(np.int32))
        else:
            state = exploit(state, full_source.astype(np.int32), full)
        for i in recipients:
            fields[chunk[i].name].update(
                pbt_exploit=k, pbt_copied_from=chunk[int(source[i])].name,
                **{f"pbt_new_{name}": float(new[name][i]) for name in plan.names})
        line = f"exploit {k} after epoch {epoch}: " + "; ".join(
            f"{chunk[i].name} took {chunk[int(source[i])].name}'s state, "
            + ", ".join(f"{name} {float(new[name][i]):.4g}" for name in plan.names)
            for i in recipients)
        return state, fields, [chunk[i].name for i in recipients], [line]

    return between
