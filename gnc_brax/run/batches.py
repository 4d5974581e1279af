"""Many runs as one program, batch by batch, for online sweeps and every offline run: the run
axis of a vmapped (and, with several devices, sharded) program, driven by ``RunDriver``.

A ``Job`` says what the batches run; ``run_batches`` does the rest: the run folders, padding a
batch to its compiled size, per-run records, diverged runs frozen and counted, checkpoints of
the whole batch (checkpoint index = epochs done over all batches, so a resume continues the job
as a whole), the summary.
"""
import contextlib
import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from gnc_brax import logs
from gnc_brax.errors import ConfigError
from gnc_brax.run import checkpoint, console, distributed, manifest, runfolder, runlog
from gnc_brax.run.console import show_progress
from gnc_brax.run.driver import (RunDriver, kept_metrics, run_clock, too_many_skipped,
                                 truncate_metrics)
from gnc_brax.run.programs import still_compiling


@dataclasses.dataclass(frozen=True)
class RunSpec:
    name: str
    seed: int
    hyper: Dict[str, float]  # every traced value of this run
    swept: Dict[str, float]  # the swept ones only


@dataclasses.dataclass(frozen=True)
class Job:
    label: str  # "gnc on hopper", for the lines printed
    num_epochs: int  # per run
    steps_per_epoch: int  # per run: env steps online, updates offline
    step_field: str  # the record's count: "env_steps" or "updates"
    init: Callable  # (keys, hypers) -> batched state
    prefill: Callable  # state -> state
    epoch: Callable  # state -> (state, metrics with a leading run axis)
    hypers: Callable  # runs -> the stacked Hyper
    saved: Callable  # batched state -> what params.msgpack keeps, batched
    describe_nonfinite: Callable  # mask -> words
    run_info: Callable  # RunSpec -> that run's config.json
    summarize: Callable  # (root, runs, print_fn) -> rows
    record: Callable = lambda record: record  # the job's own fields of a record
    final: Callable = lambda record: {}  # a finished run's status fields, from its last record
    lone: bool = False  # one run, not a sweep: it writes into the root folder itself
    update_field: str = "grad_steps"  # the record's count of updates
    max_skipped: Optional[float] = None  # under --on_nonfinite skip: the epoch's limit
    # state -> (steps, seconds) of a short timed run on a copy, before a long first epoch:
    # its rate and the ETA come at once, not after the first evaluation.
    probe: Optional[Callable] = None


def run_index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def run_sharding(num_devices: int):
    if num_devices <= 1:
        return None
    mesh = jax.sharding.Mesh(np.array(distributed.mesh_devices()), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))


def run_status(run_dir: Path) -> dict:
    """status.json of a run: finished, diverged (step, epoch, quantity) or stopped."""
    return runlog.read_status(run_dir) if (Path(run_dir) / runlog.STATUS).is_file() else {}


def describe(info: dict) -> str:
    where = (f"env step {info['env_step']}" if "env_step" in info
             else f"update {info.get('update')}")
    return f"non-finite {info['quantity']} at {where} (epoch {info['epoch']})"


def run_batches(job: Job, runs: Sequence[RunSpec], root: Path, batch: int, *,
                root_info: dict, checkpoints: Optional[checkpoint.Schedule] = None,
                resume: bool = False,
                overwrite: bool = False, stop_after: Optional[int] = None,
                print_fn: Callable[[str], None] = print,
                loggers: Sequence[str] = logs.DEFAULT) -> dict:
    """The job's runs in batches of ``batch`` into ``root``, which is claimed (``runfolder``)
    for the job's life. ``loggers``: where each run's records go beside its metrics.jsonl (a
    resume keeps the job's own)."""
    with runfolder.claim(root, fresh=not resume, overwrite=overwrite) as root:
        open_logs: Dict[str, logs.RunLogs] = {}
        try:
            return _run_batches(job, runs, root, batch, root_info, checkpoints, resume,
                                stop_after, print_fn, tuple(loggers), open_logs)
        finally:
            for run_logs in open_logs.values():
                run_logs.close()


def job_identity(root_info: dict) -> dict:
    """What the job's checkpoints record of it (``checkpoint.py``): its config and values,
    its sweep (the device count aside, which a resume may change), its dataset."""
    sweep = {k: v for k, v in (root_info.get("sweep") or {}).items() if k != "devices"}
    return runlog.identity(root_info["config"], root_info["hyper"], sweep=sweep,
                           dataset=(root_info.get("dataset") or {}).get("sha256"))


def plain_json(value):
    return json.loads(json.dumps(value))


def check_member(job: Job, r: RunSpec, path: Path, root_config: dict, epochs: int,
                 finished: bool) -> None:
    """Before a resume writes anything: ``path`` holds member ``r`` of this job (the root's
    recorded config with the member's seed, its traced values) and nothing else, with its
    records of epochs 1 to ``epochs`` in order (fewer where it diverged)."""
    what = f"member {r.name} of {path.parent.parent}"
    if not path.is_dir():
        raise ConfigError(f"{what} is missing ({path}); it can't be resumed: start the runs "
                          f"again with --overwrite")
    try:
        info = runlog.read_config(path)
    except ConfigError as e:
        raise ConfigError(f"{what}: {e}; refusing to resume") from None
    want = {**plain_json(job.run_info(r)), "config": plain_json({**root_config, "seed": r.seed})}
    for part in ("config", "hyper", "sweep_run"):
        if plain_json(info.get(part)) != want.get(part):
            raise ConfigError(f"{what}: its config.json's {part} is not this member's (another "
                              f"run wrote it?); refusing to resume")
    if (path / checkpoint.FOLDER).exists():
        raise ConfigError(f"{what} holds {checkpoint.FOLDER}/, a single run's; another run "
                          f"wrote into it: refusing to resume")
    try:
        epochs_seen = [m.get("epoch") for m in runlog.read_metrics(path)]
    except (OSError, ValueError) as e:
        raise ConfigError(f"{what}: {path / runlog.METRICS} can't be read ({e})") from None
    diverged = run_status(path).get("status") == "diverged"
    kept = [e for e in epochs_seen if isinstance(e, int) and e <= epochs]
    if kept != list(range(1, len(kept) + 1)) or not (len(kept) == epochs or diverged and kept):
        raise ConfigError(f"{what}: {path / runlog.METRICS} holds epochs {epochs_seen[:8]}"
                          f"{'...' if len(epochs_seen) > 8 else ''}, not 1 to {epochs} in "
                          f"order; refusing to resume")
    if finished and not (path / runlog.PARAMS).is_file():
        raise ConfigError(f"{what} finished but has no {runlog.PARAMS}; refusing to resume")


def _member_folder(path: Path) -> Path:
    """A sweep member's folder inside the claimed root: made as a folder of ours (``runs/``
    too), or emptied of a discarded try by its manifest (nothing else in it is touched)."""
    if path.is_dir() and not manifest.kept(path) and any(path.iterdir()):
        raise manifest.refusal(path, "sweep member", [])  # written before manifests
    manifest.subfolder(manifest.subfolder(path.parent.parent, path.parent.name), path.name)
    manifest.clear(path)
    return path


def _run_batches(job, runs, root, batch, root_info, checkpoints, resume, stop_after,
                 print_fn, loggers, open_logs) -> dict:
    start, _ = run_clock()  # from a command's launch
    checkpoints = checkpoints or checkpoint.Schedule()  # every 10 minutes, at the end, on a stop
    num_devices = distributed.device_count()
    sharding = run_sharding(num_devices)
    chunks = [list(runs[i:i + batch]) for i in range(0, len(runs), batch)]
    folder = (lambda r: Path(root)) if job.lone else (lambda r: Path(root) / "runs" / r.name)
    done, state, wall_offset = 0, None, 0.0
    diverged: Dict[str, dict] = {}  # run name -> where it diverged, in the current batch
    last: Dict[str, dict] = {}  # run name -> its last record
    step_key = job.step_field[:-1]  # where a divergence happened: "env_step" or "update"

    def inputs(chunk, placed=True):
        """(keys, hypers), padded to ``batch`` runs with copies of the last: every batch has
        the same shape and reuses the compiled program."""
        padded = list(chunk) + [chunk[-1]] * (batch - len(chunk))
        keys = jnp.stack([jax.random.PRNGKey(r.seed) for r in padded])
        hypers = job.hypers(padded)
        return jax.device_put((keys, hypers), sharding) if placed and sharding else (keys, hypers)

    def open_log(r, kept=()):
        info = runlog.read_config(folder(r)) if distributed.is_primary() else {}
        open_logs[r.name] = logs.RunLogs(loggers, folder(r), info, job.step_field, kept,
                                         print_fn)

    def finish(chunk, state):
        saved = distributed.to_host(job.saved(state))  # a collective; process 0 writes
        for r in chunk:
            open_logs.pop(r.name).close()
        for j, r in enumerate(chunk):
            # A diverged run's parameters are its last finite ones (frozen when it diverged).
            runlog.atomic_write(folder(r) / runlog.PARAMS, serialization.msgpack_serialize(
                serialization.to_state_dict(run_index(saved, j))))
            runlog.write_json(folder(r) / runlog.STATUS,
                              {"finished": False, "status": "diverged", **diverged[r.name]}
                              if r.name in diverged else {"finished": True, "status": "finished",
                                                          **job.final(last.get(r.name, {}))})

    if resume:
        loggers = logs.recorded(runlog.read_config(root))
        template = jax.eval_shape(job.init, *inputs(chunks[0], placed=False))
        state, progress, done = checkpoint.restore(
            root, template, job_identity(root_info), shardings=None if sharding is None else
            jax.tree_util.tree_map(lambda _: sharding, template))
        wall_offset = float(progress.get("wall_s", 0.0))
        c_done, e_done = divmod(done - 1, job.num_epochs)
        if not job.lone:  # each member as a single run's resume checks its folder
            recorded = runlog.read_config(root)["config"]
            for c, chunk in enumerate(chunks[:c_done + 1]):
                for r in chunk:
                    check_member(job, r, folder(r), recorded, job.num_epochs if c < c_done
                                 else e_done + 1, finished=c < c_done)
        steps = np.asarray(distributed.to_host(state.nonfinite_step))
        kept = [kept_metrics(folder(r), e_done + 1, complete=False) for r in chunks[c_done]]
        for j, r in enumerate(chunks[c_done]):  # every check above, before these writes
            truncate_metrics(folder(r), e_done + 1, kept[j])
            open_log(r, kept[j])
            if kept[j]:
                last[r.name] = kept[j][-1]
            status = run_status(folder(r))
            if steps[j] >= 0 and status.get("status") == "diverged":
                diverged[r.name] = {k: status[k] for k in (step_key, "epoch", "quantity")}
            else:  # running again, whatever a later, discarded epoch wrote
                runlog.write_json(folder(r) / runlog.STATUS, {"finished": False})
        if e_done + 1 == job.num_epochs:  # that batch had finished: close it, start the next
            finish(chunks[c_done], state)
            state, diverged = None, {}
        print_fn(f"resuming {root} after {done} epochs")
    else:
        runlog.write_json(root / runlog.CONFIG, {**root_info, "run": {
            "checkpoint": checkpoints.as_dict(), "loggers": list(loggers)}})
        runlog.write_json(root / runlog.STATUS, {"finished": False})

    driver = RunDriver(root, checkpoints, wall_offset=wall_offset, stop_after=stop_after,
                       start=start, identity=job_identity(root_info),
                       resume_hint=runlog.resume_hint(root, root_info, "gnc_brax.sweep"))
    last_state, compiled = state, False
    total_epochs = len(chunks) * job.num_epochs
    with driver:
        for c, chunk in enumerate(chunks, 1):
            first_epoch = done - (c - 1) * job.num_epochs + 1
            if first_epoch > job.num_epochs:
                continue  # finished before the resume
            tag = f"[batch {c}/{len(chunks)}]" if len(chunks) > 1 else ""
            if state is None:
                for r in chunk:
                    if not job.lone:
                        _member_folder(folder(r))
                        runlog.write_json(folder(r) / runlog.CONFIG, job.run_info(r))
                    open_log(r)
                t0 = time.perf_counter()
                if not compiled:
                    console.doing("tracing and compiling init and prefill")
                    print_fn(f"{tag}{' ' if tag else ''}compiling init and prefill")
                with still_compiling(print_fn, "init and prefill") if not compiled else \
                        contextlib.nullcontext():
                    state = job.prefill(job.init(*inputs(chunk)))
                    jax.block_until_ready(state)
                then = ("" if compiled else
                        "; compiling the training epoch (the first epoch waits for it)")
                print_fn(f"{tag}{' ' if tag else ''}started in {time.perf_counter() - t0:.1f}s"
                         f"{then}")
                driver.restart_clock()
            if job.probe is not None and not compiled:
                with still_compiling(print_fn, "a copy of the updates, to time them"):
                    steps, seconds = job.probe(state)
                rate = steps / seconds
                left = (total_epochs - done) * job.steps_per_epoch / rate
                print_fn(f"{tag}{' ' if tag else ''}first {steps} "
                         f"{job.step_field.replace('_', ' ')} (timed on a copy): "
                         f"{runlog.format_count(rate)}/s per run; ~"
                         f"{runlog.format_duration(left)} to go, evaluations aside")
                driver.restart_clock()
            for e in range(first_epoch, job.num_epochs + 1):
                state, metrics = driver.timed(job.epoch, state, compiling=not compiled,
                                              during_call=None if compiled else still_compiling(
                                                  print_fn, "the training epoch"))
                scores = []  # offline runs' normalized scores, for the screen
                rates = driver.rates(job.steps_per_epoch * len(chunk))  # real runs, no padding
                for j, r in enumerate(chunk):
                    if r.name in diverged:
                        continue  # frozen since it diverged: nothing new to report
                    record = {k: float(v[j]) for k, v in metrics.items()}
                    record.update(epoch=e, **{job.step_field: int(metrics[job.step_field][j])},
                                  **rates)
                    record = job.record(record)
                    skipped = too_many_skipped(last.get(r.name, {}), record, job.max_skipped,
                                               job.update_field)
                    if skipped:
                        diverged[r.name] = {step_key: int(record[job.step_field]), "epoch": e,
                                            "quantity": f"updates ({skipped})"}
                    elif int(metrics["nonfinite_step"][j]) >= 0:
                        # Its last line: the evaluation of its last finite parameters.
                        diverged[r.name] = {step_key: int(metrics["nonfinite_step"][j]),
                                            "epoch": e, "quantity": job.describe_nonfinite(
                                                int(metrics["nonfinite_what"][j]))}
                    if r.name in diverged:
                        record["diverged"] = True
                        runlog.write_json(folder(r) / runlog.STATUS, {
                            "finished": False, "status": "diverged", **diverged[r.name]})
                        print_fn(f"{tag} {r.name} diverged: {describe(diverged[r.name])}; it "
                                 f"stops learning")
                    runlog.append_metrics(folder(r), record)
                    open_logs[r.name].write(record)
                    last[r.name] = record
                    if r.name not in diverged and np.isfinite(record.get("normalized_score",
                                                                            np.nan)):
                        scores.append(record["normalized_score"])  # none without references
                alive = [j for j, r in enumerate(chunk) if r.name not in diverged]
                returns = np.asarray(metrics["eval_return"])[alive]
                # The compiling epoch's rate would be the compiler's: its seconds instead.
                speed = (f"{runlog.format_count(rates['sps'])}/s in all" if compiled else
                         f"compiled and ran in {driver.interval_s:.1f}s")
                left = total_epochs - done - 1
                show_progress(print_fn, (
                    f"{tag}[{e}/{job.num_epochs}] {job.step_field.replace('_', ' ')} "
                    f"{runlog.format_count(int(metrics[job.step_field][0]))} per run, {speed}, "
                    f"eval mean {np.mean(returns) if alive else np.nan:.2f} best "
                    f"{np.max(returns) if alive else np.nan:.2f}"
                    + (f", normalized score mean {np.mean(scores):.1f}" if scores else "")
                    + (f" ({len(chunk) - len(alive)} diverged)" if diverged else "")
                    + (f", left ~{runlog.format_duration(driver.seconds_left(left))}"
                       if driver.intervals else "")),
                    (done + 1) / total_epochs)
                compiled = True
                driver.arm()  # compiled: a signal stops at an epoch's end, with a checkpoint
                done += 1

                def stopped():
                    for r in chunk:
                        if r.name not in diverged:
                            runlog.write_json(folder(r) / runlog.STATUS,
                                              {"finished": False, "status": "stopped",
                                               "epoch": e})

                driver.end_epoch(done, state, final=c == len(chunks) and e == job.num_epochs,
                                 on_stop=stopped)
            finish(chunk, state)
            last_state, state, diverged = state, None, {}
    table = job.summarize(root, runs, print_fn) if distributed.is_primary() and not job.lone \
        else []
    lost = {r.name: run_status(folder(r)) for r in runs}
    lost = {name: s for name, s in lost.items() if s.get("status") == "diverged"}
    if not job.lone:
        runlog.write_json(root / runlog.STATUS, {"finished": True, "wall_s": driver.wall(),
                                                 "runs": len(runs), "diverged": len(lost)})
    print_fn(f"{job.label} finished: {len(runs)} run{'s' if len(runs) > 1 else ''}, " + (
        f"{len(lost)} diverged: " + "; ".join(f"{n} ({describe(s)})" for n, s in lost.items())
        if lost else "none diverged") + f"; results in {root}")
    return {"root": str(root), "table": table, "state": last_state, "diverged": sorted(lost),
            "wall_s": driver.wall()}
