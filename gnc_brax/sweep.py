"""Many runs as one program: seeds and traced hyperparameters are a vmapped (and, with several
devices, sharded) run axis of the same jitted loop.

    python train.py --env hopper --algo gnc --sweep beta=0,0.01,0.05,0.1,0.2 --seeds 5
"""
import csv
import dataclasses
import itertools
import math
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from gnc_brax import distributed, runlog, stats
from gnc_brax.config import (ConfigError, TrainConfig, check_read, default_hyper, make_hyper,
                             validate_hyper)
from flax import serialization

from gnc_brax.runner import (MEMORY_FRACTION, device_memory_bytes, estimate_buffer_bytes,
                             prepare_run_dir, resolved_config)

@dataclasses.dataclass(frozen=True)
class RunSpec:
    name: str
    seed: int
    hyper: Dict[str, float]  # every traced value of this run
    swept: Dict[str, float]  # the swept ones only


def parse_axes(items: Sequence[str], algo: str, config_cls=TrainConfig) -> List[Tuple[str, List[float]]]:
    """``["beta=0,0.1", "alpha=0.1,0.2"]`` -> ``[("beta", [0, .1]), ("alpha", [.1, .2])]``;
    only traced hyperparameters that ``algo`` reads."""
    static = {f.name for f in dataclasses.fields(config_cls)}
    sweepable = ", ".join(default_hyper(algo))
    axes, seen = [], set()
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip().lstrip("-")
        if not sep or not values.strip():
            raise ConfigError(f"--sweep {item!r}: write NAME=V1,V2,... (e.g. beta=0,0.05,0.1)")
        if name in static:
            raise ConfigError(
                f"--sweep {name}: can't be swept, it is static (it fixes array shapes or the "
                f"program, which all runs of a sweep share); sweepable: {sweepable}")
        check_read(config_cls, algo, [name], {})
        if name not in default_hyper(algo):
            raise ConfigError(f"--sweep {name}: unknown hyperparameter; sweepable: {sweepable}")
        if name in seen:
            raise ConfigError(f"--sweep {name} given twice")
        seen.add(name)
        parsed = []
        for text in values.split(","):
            try:
                value = float(text)
            except ValueError:
                raise ConfigError(f"--sweep {name}: not a number: {text!r}") from None
            validate_hyper(algo, {name: value})
            parsed.append(value)
        axes.append((name, parsed))
    return axes


def expand(axes, num_seeds: int, first_seed: int, base_hyper: Dict[str, float]) -> List[RunSpec]:
    names = [name for name, _ in axes]
    runs = []
    for values in itertools.product(*[v for _, v in axes]):
        swept = dict(zip(names, values))
        for seed in range(first_seed, first_seed + num_seeds):
            label = "_".join(f"{k}={v:g}" for k, v in swept.items())
            name = f"{label}_seed={seed}" if label else f"seed={seed}"
            runs.append(RunSpec(name, seed, {**base_hyper, **swept}, swept))
    return runs


def stack_hypers(algo: str, runs: Sequence[RunSpec]):
    return make_hyper(algo, {k: np.array([r.hyper[k] for r in runs], np.float32)
                             for k in runs[0].hyper})


def plan_batch(config: TrainConfig, num_runs: int, runs_per_batch: Optional[int],
               num_devices: int) -> int:
    """Runs per compiled batch: all of them if memory allows; a multiple of the devices."""
    per_run = estimate_buffer_bytes(config)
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


def run_sharding(num_devices: int):
    if num_devices <= 1:
        return None
    mesh = jax.sharding.Mesh(np.array(distributed.mesh_devices()), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))


def make_sweep_fns(trainer):
    """jit(vmap(...)) of init, prefill and epoch: one program for any values of ``Hyper``."""
    init = jax.jit(jax.vmap(trainer.init))
    prefill = jax.jit(jax.vmap(trainer.prefill), donate_argnums=0)
    epoch = jax.jit(jax.vmap(trainer.epoch), donate_argnums=0)
    return init, prefill, epoch


def run_index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def run_sweep(config: TrainConfig, base_hyper: Dict[str, float], axes, num_seeds: int,
              out: Path, *, runs_per_batch: Optional[int] = None, overwrite: bool = False,
              print_fn: Callable[[str], None] = print, trainer=None, fns=None,
              resume: bool = False, checkpoints: Optional["checkpoint.Schedule"] = None,
              stop_after_epochs: Optional[int] = None) -> dict:
    """All runs, batch by batch; the batch's vmapped state is checkpointed as ``checkpoints``
    says (by default every 10 minutes, at the end of every batch and on a stop; checkpoint
    step = epochs done over the whole sweep), so ``resume`` continues a sweep as a whole.
    ``stop_after_epochs`` (sweep-wide epochs) acts like a SIGTERM there, for tests."""
    from gnc_brax import checkpoint
    checkpoints = checkpoints or checkpoint.Schedule()
    from gnc_brax.loop import make_train
    from gnc_brax.runner import Interrupted, _StopSignals

    start = time.perf_counter()
    runs = expand(axes, num_seeds, config.seed, base_hyper)
    num_devices = distributed.device_count()
    batch = plan_batch(config, len(runs), runs_per_batch, num_devices)
    trainer = trainer or make_train(config)
    init, prefill, epoch = fns or make_sweep_fns(trainer)
    sharding = run_sharding(num_devices)
    chunks = [runs[i:i + batch] for i in range(0, len(runs), batch)]
    done, state, wall_offset = 0, None, 0.0
    diverged: Dict[str, dict] = {}  # run name -> where it diverged, in the current batch
    if resume:
        sweep_dir = Path(out)
        template = jax.eval_shape(init, *_batch_inputs(config.algo, chunks[0], batch, None))
        state, progress, done = checkpoint.restore(
            sweep_dir, template, shardings=None if sharding is None else
            jax.tree_util.tree_map(lambda _: sharding, template))
        wall_offset = float(progress.get("wall_s", 0.0))
        c_done, e_done = divmod(done - 1, config.num_evals)
        for r in chunks[c_done]:
            from gnc_brax.runner import truncate_metrics
            truncate_metrics(sweep_dir / "runs" / r.name, e_done + 1)
        diverged = _restored_divergence(sweep_dir, chunks[c_done], state)
        if e_done + 1 == config.num_evals:  # that batch had finished: close it, start the next
            _finish_batch(trainer, sweep_dir, chunks[c_done], state, diverged)
            state, diverged = None, {}
        print_fn(f"resuming the sweep in {sweep_dir} after {done} epochs")
    else:
        sweep_dir = prepare_run_dir(out, overwrite)
        info = resolved_config(config, base_hyper, trainer)
        info["sweep"] = {"axes": [{"name": n, "values": v} for n, v in axes],
                         "seeds": num_seeds, "runs": [r.name for r in runs],
                         "runs_per_batch": batch, "devices": num_devices}
        info["run"] = {"checkpoint": checkpoints.as_dict()}
        runlog.write_json(sweep_dir / runlog.CONFIG, info)
        runlog.write_json(sweep_dir / runlog.STATUS, {"finished": False})
    print_fn(f"sweep of {len(runs)} runs ({batch} at a time on {num_devices} device"
             f"{'s' if num_devices > 1 else ''}): {config.algo} on {config.env}, "
             f"{config.num_envs} envs per run; folder {sweep_dir}")

    steps_per_epoch = trainer.schedule.steps_per_epoch * config.num_envs
    last_state = state
    with _StopSignals() as stop, checkpoint.Writer(sweep_dir, checkpoints.keep) as writer:
        last_write = mark = time.perf_counter()
        compiled = False
        for c, chunk in enumerate(chunks, 1):
            first_epoch = done - (c - 1) * config.num_evals + 1
            if first_epoch > config.num_evals:
                continue  # finished before the resume
            if state is None:
                for r in chunk:
                    run_dir = prepare_run_dir(sweep_dir / "runs" / r.name, overwrite=True)
                    run_info = resolved_config(config, r.hyper, trainer)
                    run_info["config"]["seed"] = r.seed
                    run_info["sweep_run"] = {"swept": r.swept, "seed": r.seed}
                    runlog.write_json(run_dir / runlog.CONFIG, run_info)
                t0 = time.perf_counter()
                state = prefill(init(*_batch_inputs(config.algo, chunk, batch, sharding)))
                jax.block_until_ready(state)
                print_fn(f"[batch {c}/{len(chunks)}] prefilled in {time.perf_counter() - t0:.1f}s"
                         f"{'' if compiled else ' (the first epoch compiles)'}")
                mark = time.perf_counter()
            for e in range(first_epoch, config.num_evals + 1):
                t = time.perf_counter()
                state, metrics = epoch(state)
                metrics = distributed.to_host(metrics)
                now = time.perf_counter()
                dt, interval, mark = now - t, now - mark, now
                wall = wall_offset + now - start
                # Rates by wall clock: the first epoch of a batch includes its compile.
                rate = steps_per_epoch * len(chunk) / interval
                for j, r in enumerate(chunk):
                    if r.name in diverged:
                        continue  # frozen since it diverged: nothing new to report
                    record = {k: float(v[j]) for k, v in metrics.items()}
                    record.update(epoch=e, env_steps=int(metrics["env_steps"][j]),
                                  grad_steps=int(metrics["grad_steps"][j]), wall_s=wall,
                                  epoch_s=dt, sps=rate,
                                  compute_sps=steps_per_epoch * len(chunk) / dt)
                    if int(metrics["nonfinite_step"][j]) >= 0:
                        # Its last line: the evaluation of its last finite parameters.
                        diverged[r.name] = _divergence(trainer, metrics, j, e)
                        record["diverged"] = True
                        runlog.write_json(sweep_dir / "runs" / r.name / runlog.STATUS,
                                          {"finished": False, "status": "diverged",
                                           **diverged[r.name]})
                        print_fn(f"[batch {c}/{len(chunks)}] {r.name} diverged: "
                                 f"{_describe(diverged[r.name])}; it stops learning")
                    runlog.append_metrics(sweep_dir / "runs" / r.name, record)
                alive = [j for j, r in enumerate(chunk) if r.name not in diverged]
                returns = np.asarray(metrics["eval_return"])[alive]
                compiling = "" if compiled else " (this epoch compiled the program)"
                compiled = True
                print_fn(f"[batch {c}/{len(chunks)}][{e}/{config.num_evals}] steps "
                         f"{runlog.format_count(int(metrics['env_steps'][0]))} per run, "
                         f"{runlog.format_count(rate)} steps/s in all{compiling}, "
                         f"eval mean {np.mean(returns) if alive else np.nan:.1f} best "
                         f"{np.max(returns) if alive else np.nan:.1f}"
                         + (f" ({len(chunk) - len(alive)} diverged)" if diverged else ""))
                done += 1
                signum = distributed.agree_max(stop.received or 0)  # one stops, all stop
                stopping = signum > 0 or done == stop_after_epochs
                due = checkpoints.due(done, time.perf_counter() - last_write,
                                      final=e == config.num_evals or stopping)
                if distributed.agree_max(int(due)):
                    writer.save(done, state, {"wall_s": wall, "epoch": done})
                    last_write = time.perf_counter()
                if stopping and not (c == len(chunks) and e == config.num_evals):
                    writer.wait()
                    code = 128 + (signum or 15)
                    for r in chunk:
                        if r.name not in diverged:
                            runlog.write_json(sweep_dir / "runs" / r.name / runlog.STATUS,
                                              {"finished": False, "status": "stopped",
                                               "epoch": e})
                    raise Interrupted(
                        f"stopped by signal {code - 128} after {done} sweep epochs; checkpoint "
                        f"in {sweep_dir / checkpoint.FOLDER / str(done)}; continue with: "
                        f"python train.py --resume {sweep_dir}", code)
            _finish_batch(trainer, sweep_dir, chunk, state, diverged)
            last_state, state, diverged = state, None, {}
    table = summarize(sweep_dir, runs, axes, config, print_fn) if distributed.is_primary() else []
    lost = {r.name: run_status(sweep_dir / "runs" / r.name) for r in runs}
    lost = {name: s for name, s in lost.items() if s.get("status") == "diverged"}
    runlog.write_json(sweep_dir / runlog.STATUS,
                      {"finished": True, "wall_s": wall_offset + time.perf_counter() - start,
                       "runs": len(runs), "diverged": len(lost)})
    print_fn(f"sweep finished: {len(runs)} runs, " + (
        f"{len(lost)} diverged: " + "; ".join(f"{n} ({_describe(s)})" for n, s in lost.items())
        if lost else "none diverged"))
    return {"sweep_dir": str(sweep_dir), "table": table, "state": last_state,
            "diverged": sorted(lost)}


def _divergence(trainer, metrics, j: int, epoch: int) -> dict:
    return {"env_step": int(metrics["nonfinite_step"][j]), "epoch": epoch,
            "quantity": trainer.describe_nonfinite(int(metrics["nonfinite_what"][j]))}


def _describe(info: dict) -> str:
    return f"non-finite {info['quantity']} at env step {info['env_step']} (epoch {info['epoch']})"


def _restored_divergence(sweep_dir: Path, chunk, state) -> Dict[str, dict]:
    """The runs of a restored batch that had diverged by its checkpoint (their status says
    where); the others are running again, whatever a later, discarded epoch wrote."""
    steps = np.asarray(distributed.to_host(state.nonfinite_step))
    out = {}
    for j, r in enumerate(chunk):
        status = run_status(sweep_dir / "runs" / r.name)
        if steps[j] >= 0 and status.get("status") == "diverged":
            out[r.name] = {k: status[k] for k in ("env_step", "epoch", "quantity")}
        else:
            runlog.write_json(sweep_dir / "runs" / r.name / runlog.STATUS, {"finished": False})
    return out


def run_status(run_dir: Path) -> dict:
    """status.json of a sweep's run: finished, diverged (env_step, epoch, quantity) or
    stopped."""
    try:
        return runlog.read_json(Path(run_dir) / runlog.STATUS)
    except (OSError, ValueError):
        return {}


def _finish_batch(trainer, sweep_dir: Path, chunk, state, diverged: Dict[str, dict]) -> None:
    # Gathered once from every process (a collective), then written by process 0.
    saved = distributed.to_host(jax.vmap(trainer.saved)(state))
    for j, r in enumerate(chunk):
        run_dir = Path(sweep_dir) / "runs" / r.name
        # A diverged run's parameters are its last finite ones (frozen when it diverged).
        runlog.atomic_write(run_dir / runlog.PARAMS, serialization.msgpack_serialize(
            serialization.to_state_dict(run_index(saved, j))))
        runlog.write_json(run_dir / runlog.STATUS,
                          {"finished": False, "status": "diverged", **diverged[r.name]}
                          if r.name in diverged else {"finished": True, "status": "finished"})


def _batch_inputs(algo: str, chunk, batch: int, sharding):
    """(keys, hypers) of a batch, padded to ``batch`` runs with copies of its last run, so
    every batch has the same shape and reuses the compiled program."""
    padded = list(chunk) + [chunk[-1]] * (batch - len(chunk))
    keys = jnp.stack([jax.random.PRNGKey(r.seed) for r in padded])
    hypers = stack_hypers(algo, padded)
    if sharding is not None:
        keys, hypers = jax.device_put((keys, hypers), sharding)
    return keys, hypers


def resume_sweep_args(info: dict):
    """The saved sweep's (axes, seeds, runs_per_batch) from its config.json."""
    sweep = info["sweep"]
    axes = [(a["name"], [float(v) for v in a["values"]]) for a in sweep["axes"]]
    return axes, int(sweep["seeds"]), int(sweep["runs_per_batch"])


def summarize(sweep_dir: Path, runs: Sequence[RunSpec], axes, config: TrainConfig,
              print_fn=print) -> List[dict]:
    """summary.csv, a printed table, return-vs-parameter and learning-curve plots."""
    names = [n for n, _ in axes]
    groups: Dict[Tuple, List[RunSpec]] = {}
    for r in runs:
        groups.setdefault(tuple(r.swept[n] for n in names), []).append(r)
    rows, curves = [], {}
    for values, members in groups.items():
        metrics = [runlog.read_metrics(Path(sweep_dir) / "runs" / r.name) for r in members]
        # Over every seed: a diverged one counts with its last finite evaluation.
        s = stats.mean_ci([stats.run_score(m) for m in metrics])
        lost = sum(run_status(Path(sweep_dir) / "runs" / r.name).get("status") == "diverged"
                   for r in members)
        row = dict(zip(names, values))
        row.update(seeds=s["n"], diverged=lost, mean=s["mean"], std=s["std"],
                   ci95_low=s["mean"] - s["ci95"], ci95_high=s["mean"] + s["ci95"])
        rows.append(row)
        label = ", ".join(f"{n}={v:g}" for n, v in zip(names, values)) or config.algo
        longest = max(metrics, key=len)
        curves[label] = {"x": [line["env_steps"] for line in longest],
                         "runs": [stats.padded_curve(m, len(longest)) for m in metrics]}
    fields = names + ["seeds", "diverged", "mean", "std", "ci95_low", "ci95_high"]
    with open(Path(sweep_dir) / "summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    header = (" ".join(f"{n:>10}" for n in names)
              + f" {'seeds':>5} {'diverged':>8} {'mean':>10} {'std':>9} {'95% CI':>21}")
    print_fn(f"final eval return over all seeds, {config.algo} on {config.env} (a diverged "
             f"seed scores its last finite evaluation):")
    print_fn(header)
    for row in rows:
        print_fn(" ".join(f"{row[n]:>10g}" for n in names)
                 + f" {row['seeds']:>5} {row['diverged']:>8} {row['mean']:>10.2f} "
                 f"{row['std']:>9.2f} "
                 f"[{row['ci95_low']:>9.2f}, {row['ci95_high']:>9.2f}]")
    title = f"{config.algo} on {config.env}"
    stats.plot_curves(Path(sweep_dir) / "curves.png", curves, title)
    if names:
        first, rest = names[0], names[1:]
        by_rest: Dict[str, Dict[float, dict]] = {}
        for row in rows:
            label = ", ".join(f"{n}={row[n]:g}" for n in rest)
            by_rest.setdefault(label, {})[row[first]] = {"mean": row["mean"],
                                                         "ci95": row["mean"] - row["ci95_low"]}
        stats.plot_final_vs_param(Path(sweep_dir) / f"return_vs_{first}.png", first, by_rest,
                                  title)
    return rows
