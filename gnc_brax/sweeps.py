"""Many runs as one program: seeds and traced hyperparameters are a vmapped (and, with several
devices, sharded) run axis of the same jitted loop.

    python train.py --env hopper --algo gnc --sweep beta=0,0.01,0.05,0.1,0.2 --seeds 5
"""
import dataclasses
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence

import jax
import jax.numpy as jnp

from gnc_brax import distributed, logs, pbt, pbt_report
from gnc_brax.axes import expand
from gnc_brax.records import runlog
from gnc_brax.summary import summarize
from gnc_brax.config import ConfigError, TrainConfig, make_hyper
from gnc_brax.run.host_loop import drive
from envs import spec_for
from gnc_brax.run.kind import RunKind
from gnc_brax.records.members import RunSpec
from gnc_brax.run.programs import RUN_ONCE
from gnc_brax.run.runner import (MEMORY_FRACTION, cpu_hint, device_memory_bytes,
                             estimate_buffer_bytes, resolved_config)

def stack_hypers(algo: str, runs: Sequence[RunSpec]):
    """Every run's full ``Hyper`` (the fields the algorithm does not read too), stacked: each
    field gets the run axis that the vmap maps over."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x),
                                  *[make_hyper(algo, r.hyper) for r in runs])


def plan_batch(config: TrainConfig, num_runs: int, runs_per_batch: Optional[int],
               num_devices: int, env=None) -> int:
    """Runs per compiled batch: all of them if memory allows; a multiple of the devices.
    ``env``: the run's ``EnvSpec`` where it is a user's object."""
    per_run = estimate_buffer_bytes(config, env=env)
    free = device_memory_bytes()
    budget = None if free is None else MEMORY_FRACTION * free * num_devices
    fits = num_runs if budget is None else int(budget // max(per_run, 1))
    fits = (fits // num_devices) * num_devices
    batch = runs_per_batch or num_runs
    batch = -(-batch // num_devices) * num_devices
    if budget is not None and per_run * batch > budget:
        hint = (f"--runs_per_batch {fits} fits" if fits >= 1 else
                "not even one run fits per device; lower --buffer_size")
        raise ConfigError(
            f"{batch} runs need {per_run * batch / 2**30:.2f} GiB of replay buffers but the "
            f"device{'s have' if num_devices > 1 else ' has'} {budget / MEMORY_FRACTION / 2**30:.2f} GiB "
            f"free; {hint}")
    return batch


def make_sweep_fns(trainer):
    """jit(vmap(...)) of init, prefill and epoch: one program for any values of ``Hyper``."""
    init = jax.jit(jax.vmap(trainer.init), compiler_options=RUN_ONCE)
    prefill = jax.jit(jax.vmap(trainer.prefill), donate_argnums=0, compiler_options=RUN_ONCE)
    epoch = jax.jit(jax.vmap(trainer.epoch), donate_argnums=0)
    return init, prefill, epoch


def run_sweep(config: TrainConfig, base_hyper: Dict[str, float], axes, num_seeds: int,
              out: Path, *, runs_per_batch: Optional[int] = None, overwrite: bool = False,
              print_fn: Callable[[str], None] = print, trainer=None, env=None, fns=None,
              resume: Optional[dict] = None,
              checkpoints: Optional["checkpoint.Schedule"] = None,
              stop_after_epochs: Optional[int] = None,
              loggers: Sequence[str] = logs.DEFAULT, pbt_every: Optional[int] = None) -> dict:
    """All runs, batch by batch (``host_loop.drive``); the batch's vmapped state is
    checkpointed as ``checkpoints`` says (by default every 10 minutes, at the end of every
    batch and on a stop; checkpoint step = epochs done over the whole sweep), so ``resume``
    (its config.json as ``records.resumed`` read it) continues a sweep as a whole.
    ``stop_after_epochs`` (sweep-wide epochs) acts like a SIGTERM there, for tests.
    ``pbt_every``: population-based training (``gnc_brax.pbt``), an exploit every that many
    evaluations. ``trainer``: one made for ``config`` (``loop.make_train``),
    else one is made with ``env`` (the request's ``EnvSpec``, or None: the registry's)."""
    from gnc_brax.loop import make_train  # lazy: mujoco
    env = trainer.spec if trainer is not None else spec_for(config.env, env)
    runs = expand(axes, num_seeds, config.seed, base_hyper)
    num_devices = distributed.device_count()
    pbt.check(pbt_every, axes, len(runs), config.num_evals, runs_per_batch, config.algo,
              dataclasses.asdict(config))
    batch = plan_batch(config, len(runs), runs_per_batch, num_devices, env)
    if pbt_every is not None and batch < len(runs):
        raise ConfigError(f"--pbt trains its {len(runs)} members at once, but only {batch} "
                          f"fit in memory; lower --buffer_size or the population")
    trainer = (trainer or make_train(config, env=env, runs=batch)).for_runs(batch)
    config = dataclasses.replace(config, impl=trainer.impl)  # config.json: the one used
    init, prefill, epoch = fns or make_sweep_fns(trainer)

    root_info = resolved_config(config, base_hyper, trainer)
    root_info["sweep"] = {"axes": [{"name": n, "values": v} for n, v in axes],
                          "seeds": num_seeds, "runs": [r.name for r in runs],
                          "runs_per_batch": batch, "devices": num_devices}
    if pbt_every is None:
        kind = Sweep(config, trainer, axes, (init, prefill, epoch))
    else:
        root_info["sweep"]["pbt"] = {"every": pbt_every}
        kind = PopulationSweep(config, trainer, axes, (init, prefill, epoch), pbt_every)
    every = "every evaluation" if pbt_every == 1 else f"every {pbt_every} evaluations"
    what = (f"population-based training of {len(runs)} members (an exploit after {every}, "
            if pbt_every else f"sweep of {len(runs)} runs (")
    print_fn(f"{what}{batch} at a time on {num_devices} device"
             f"{'s' if num_devices > 1 else ''}): {config.algo} on {config.env}, "
             f"{config.num_envs} envs and "
             f"{runlog.format_count(trainer.schedule.total_env_steps(config))}"
             f" steps per run; folder {out}")
    cpu_hint(trainer.spec, print_fn, config.num_envs)
    result = drive(kind, runs, Path(out), batch, root_info=root_info, checkpoints=checkpoints,
                   resume=resume, overwrite=overwrite, stop_after=stop_after_epochs,
                   print_fn=print_fn, loggers=loggers)
    return {**result, "sweep_dir": result["root"]}


class Sweep(RunKind):
    """Members of (axes x seeds) in vmapped batches, each in ``runs/NAME``; a diverged member
    is frozen and counted."""
    what = "sweep"

    def __init__(self, config: TrainConfig, trainer, axes, fns):
        self.config, self.trainer, self.axes = config, trainer, axes
        # jit(vmap(...)) (``make_sweep_fns``) as attributes, not methods that call them:
        # ``jax.eval_shape(kind.init, ...)`` must see the jit itself (its compiler options are
        # a top-level jit's only).
        self.init, self.prefill, self.epoch = fns
        self.label = f"{self.what} of {config.algo} on {config.env}"
        self.num_epochs = config.num_evals
        self.steps_per_epoch = trainer.schedule.steps_per_epoch * config.num_envs
        self.max_skipped = config.max_skipped if config.on_nonfinite == "skip" else None
        self._saved = jax.vmap(trainer.saved)

    def saved(self, state):
        return self._saved(state)

    def hypers(self, padded):
        return stack_hypers(self.config.algo, padded)

    def describe_nonfinite(self, mask):
        return self.trainer.describe_nonfinite(mask)

    def run_info(self, r: RunSpec) -> dict:
        info = resolved_config(self.config, r.hyper, self.trainer)
        info["config"]["seed"] = r.seed
        info["sweep_run"] = {"swept": r.swept, "seed": r.seed}
        return info

    def record(self, record):
        return {**record, "grad_steps": int(record["grad_steps"])}

    def summarize(self, root, runs, print_fn):
        return summarize(root, runs, self.axes, f"{self.config.algo} on {self.config.env}",
                         print_fn=print_fn)


class PopulationSweep(Sweep):
    """A sweep trained as one population (``gnc_brax.pbt``): after every ``every``-th
    evaluation, the worst members take the state of the best with perturbed values. Every
    member records every epoch (a diverged one may be replaced and learn again)."""
    what, records_every_run = "population-based training", True

    def __init__(self, config: TrainConfig, trainer, axes, fns, every: int):
        super().__init__(config, trainer, axes, fns)
        self.plan = pbt.make_plan(every, axes, config.algo, config.seed)
        self._between = pbt.make_between(self.plan, config.num_evals)

    def between(self, state, epoch, chunk, records, diverged):
        return self._between(state, epoch, chunk, records, diverged)

    def summarize(self, root, runs, print_fn):
        return pbt_report.summarize(root, runs, self.plan,
                                    f"{self.config.algo} on {self.config.env}",
                                    print_fn=print_fn)
