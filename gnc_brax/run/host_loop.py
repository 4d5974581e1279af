"""The one host loop: every run goes through ``drive``, whatever its kind (one online run, a
sweep's batches, PBT, an offline run or sweep, a comparison's cells).

A ``kind.RunKind`` says what its programs are and how its lines read; ``drive`` does the rest,
once: the folder claimed, a resume checked before anything is rewritten, the run folders, a
batch padded to its compiled size, per-run records, diverged runs stopped or frozen and counted
(as the kind says), checkpoints of the whole batch (index = epochs done over all batches, so a
resume continues the kind's runs as a whole), signals, the summary.
"""
import hashlib
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from gnc_brax import logs, distributed
from gnc_brax.errors import ConfigError
from gnc_brax.records import checkpoint, runfolder, runlog
from gnc_brax.run import console, interrupts
from gnc_brax.run.console import show_progress
from gnc_brax.run.driver import (RunDriver, kept_metrics, run_clock, too_many_skipped,
                                 truncate_metrics)
from gnc_brax.run.kind import RunKind
from gnc_brax.records.members import (RunSpec, check_member, describe, lost_words, member_folder,
                                  run_sharding, run_status)
from gnc_brax.run.programs import still_compiling
from envs import warp


def drive(kind: RunKind, runs: Sequence[RunSpec], root: Path, batch: int, *,
            root_info: dict, checkpoints: Optional[checkpoint.Schedule] = None,
            resume: Optional[dict] = None, overwrite: bool = False,
            stop_after: Optional[int] = None,
            print_fn: Callable[[str], None] = print, loggers: Sequence[str] = logs.DEFAULT,
            on_record: Optional[Callable[[dict], None]] = None, clock=None) -> dict:
    """The runs of ``kind`` (a run kind) in batches of ``batch`` into ``root``, which is claimed
    (``runfolder``) for its life. ``loggers``: where each run's records go beside its metrics.jsonl (a
    resume keeps the kind's own); ``on_record``: called with each record once it is written;
    ``clock``: ``driver.run_clock()``'s (start, words), taken by the caller before its set-up;
    ``resume``: the folder's config.json as ``records.resumed`` read it (``Resumed.info``), to go on
    from its checkpoint; None: a fresh run."""
    created = not Path(root).exists()  # a fresh run stopped untrained removes what it made
    with runfolder.claim(root, fresh=resume is None, overwrite=overwrite) as root, \
            console.holding(root):
        interrupts.keeping((lambda: runfolder.discard_untrained(root, created))
                           if resume is None
                           else f"{root} is as it was: the same --resume continues it")
        loop = HostLoop(kind, runs, root, batch, root_info, checkpoints or checkpoint.Schedule(),
                        print_fn, tuple(loggers), on_record, clock or run_clock())
        try:
            return loop.run(resume, stop_after)
        finally:
            loop.close_logs()


class HostLoop:
    """One run kind's life on the host; each method is one phase of ``run``'s outline."""

    def __init__(self, kind, runs, root, batch, root_info, checkpoints, print_fn, loggers,
                 on_record, clock):
        self.kind, self.runs, self.root, self.batch = kind, list(runs), Path(root), batch
        self.root_info, self.checkpoints, self.print_fn = root_info, checkpoints, print_fn
        self.loggers, self.on_record = loggers, on_record
        self.start, _ = clock
        self.sharding = run_sharding(distributed.device_count()) if kind.batched else None
        self.chunks = [self.runs[i:i + batch] for i in range(0, len(self.runs), batch)]
        self.identity = kind.identity(root_info)
        self.done, self.state, self.wall_offset = 0, None, 0.0
        self.diverged: Dict[str, dict] = {}  # run name -> where it diverged, in this batch
        self.last: Dict[str, dict] = {}  # run name -> its last record
        self.open_logs: Dict[str, logs.RunLogs] = {}
        self.step_key = kind.step_field[:-1]  # where a divergence happened: "env_step", "update"
        self.compiled = False
        self.configs: Dict[str, dict] = {}  # run name -> its config.json, as written or read

    def run(self, resume: Optional[dict], stop_after: Optional[int]) -> dict:
        kind = self.kind
        self.fresh() if resume is None else self.resume(resume)
        kind.announce(self.root)
        self.driver = RunDriver(self.root, self.checkpoints, wall_offset=self.wall_offset,
                                stop_after=stop_after, start=self.start, identity=self.identity,
                                resume_hint=runlog.resume_hint(self.root, self.root_info,
                                                               kind.resume_call))
        last_state = self.state
        with self.driver:
            for c, chunk in enumerate(self.chunks, 1):
                first_epoch = self.done - (c - 1) * kind.num_epochs + 1
                if first_epoch > kind.num_epochs:
                    continue  # finished before the resume
                tag = f"[batch {c}/{len(self.chunks)}] " if len(self.chunks) > 1 else ""
                self.begin(chunk, tag)
                for e in range(first_epoch, kind.num_epochs + 1):
                    self.epoch(chunk, c, e, tag)
                self.finish(chunk)
                last_state, self.state, self.diverged = self.state, None, {}
        return self.summary(last_state)

    # --- the phases -------------------------------------------------------------------------
    def folder(self, r: RunSpec) -> Path:
        return self.kind.folder(self.root, r)

    def member(self, tree, j: int):
        return self.kind.member(tree, j)

    def inputs(self, chunk, placed=True):
        """(keys, hypers), padded to ``batch`` runs with copies of the last: every batch has
        the same shape and reuses the compiled program."""
        if not self.kind.batched:
            return jax.random.PRNGKey(chunk[0].seed), self.kind.hypers(chunk)
        padded = list(chunk) + [chunk[-1]] * (self.batch - len(chunk))
        keys = jnp.stack([jax.random.PRNGKey(r.seed) for r in padded])
        hypers = self.kind.hypers(padded)
        return (jax.device_put((keys, hypers), self.sharding) if placed and self.sharding
                else (keys, hypers))

    def open_log(self, r, kept=()):
        info = self.configs.get(r.name, {}) if distributed.is_primary() else {}
        self.open_logs[r.name] = logs.RunLogs(self.loggers, self.folder(r), info,
                                              self.kind.step_field, kept, self.print_fn)

    def close_logs(self):
        for run_logs in self.open_logs.values():
            run_logs.close()
        self.open_logs.clear()

    def fresh(self) -> None:
        written = runlog.write_config(self.root, {**self.root_info, "run": {
            "checkpoint": self.checkpoints.as_dict(), "loggers": list(self.loggers)}})
        self.configs.update({self.runs[0].name: written} if self.kind.lone else {})  # its own
        runlog.write_json(self.root / runlog.STATUS, {"finished": False})

    def resume(self, recorded: dict) -> None:
        """The checkpoint and every record checked, then the records cut back to it;
        ``recorded``: the root's config.json, read once (``records.resumed``)."""
        kind, root = self.kind, self.root
        # The eval_env and randomization_fn the run had, by name, before its state is read.
        runlog.check_given(recorded.get("given", {}), self.root_info.get("given", {}), root,
                           call=kind.resume_call)
        self.loggers = logs.recorded(recorded)
        template = jax.eval_shape(kind.init, *self.inputs(self.chunks[0], placed=False))
        placement = kind.placement(template, self.sharding)
        t = time.perf_counter()
        state, progress, done = checkpoint.restore(root, template, self.identity,
                                                   shardings=placement)
        total = len(self.chunks) * kind.num_epochs
        if done > total:  # config.json's budget lowered by hand
            raise ConfigError(f"--resume {root}: its checkpoint is of epoch {done}, past the "
                              f"{total} epochs of its config.json (edited?); refusing to resume")
        kind.check_resume(root, done, progress)
        self.wall_offset = float(progress.get("wall_s", 0.0))
        c_done, e_done = divmod(done - 1, kind.num_epochs)
        if not kind.lone:  # each member as a single run's resume checks its folder
            for c, chunk in enumerate(self.chunks[:c_done + 1]):
                for r in chunk:
                    self.configs[r.name] = check_member(
                        kind, r, self.folder(r), recorded["config"],
                        kind.num_epochs if c < c_done else e_done + 1, finished=c < c_done)
        steps = np.asarray(distributed.to_host(state.nonfinite_step))
        chunk = self.chunks[c_done]
        kept = [kept_metrics(self.folder(r), e_done + 1, complete=kind.stop_on_diverged)
                for r in chunk]
        self.check_counts(state, chunk, kept, e_done + 1)
        jax.block_until_ready(state)
        restore_s = time.perf_counter() - t
        if kind.lone:  # a raised budget is the run's from now on
            self.configs[chunk[0].name] = runlog.write_config(
                root, {**recorded, "config": self.root_info["config"]})
        for j, r in enumerate(chunk):  # every check above, before these writes
            truncate_metrics(self.folder(r), e_done + 1, kept[j])
            self.open_log(r, kept[j])
            if kept[j]:
                self.last[r.name] = kept[j][-1]
            status = run_status(self.folder(r))
            if int(self.member(steps, j)) >= 0 and status.get("status") == "diverged":
                self.diverged[r.name] = {k: status[k] for k in (self.step_key, "epoch",
                                                                 "quantity")}
            else:  # running again, whatever a later, discarded epoch wrote
                runlog.write_json(self.folder(r) / runlog.STATUS, {"finished": False})
        self.state, self.done = state, done
        self.print_fn(f"resuming {root} from the checkpoint of epoch {done} "
                      f"({runlog.format_bytes(checkpoint.size_on_disk(root, done))}, read in "
                      f"{restore_s:.1f}s)")
        if e_done + 1 == kind.num_epochs:  # that batch had finished: close it, start the next
            self.finish(chunk, wall=self.wall_offset)
            self.state, self.diverged = None, {}

    def check_counts(self, state, chunk, kept, epoch: int) -> None:
        """The record of the checkpoint's epoch counts the steps and updates the checkpoint
        holds: a count edited by hand (upward too) is refused before anything is written."""
        for field in dict.fromkeys((self.kind.step_field, self.kind.update_field)):
            counts = np.asarray(distributed.to_host(getattr(state, field)))
            for j, r in enumerate(chunk):
                last = kept[j][-1] if kept[j] else {}
                if last.get("epoch") != epoch or last.get(field) is None:
                    continue  # a member that diverged before it: its records end there
                own = int(self.member(counts, j))
                if int(last[field]) != own:
                    raise ConfigError(f"{self.folder(r) / runlog.METRICS}: epoch {epoch}'s "
                                      f"{field} is {last[field]}, its checkpoint's {own} "
                                      f"(edited by hand?); refusing to resume")

    def begin(self, chunk: List[RunSpec], tag: str) -> None:
        """A batch's folders and state: started (or restored), and its programs compiled."""
        kind = self.kind
        if self.state is None:
            for r in chunk:
                if not kind.lone:
                    member_folder(self.folder(r))
                    self.configs[r.name] = runlog.write_config(self.folder(r),
                                                               kind.run_info(r))
                self.open_log(r)
        self.state = kind.start(*self.inputs(chunk), self.state, self.wall_offset, self.print_fn,
                               tag, first=not self.compiled)
        self.compiled = self.compiled or kind.compiles_ahead
        self.driver.restart_clock()
        if self.compiled:
            self.driver.arm()  # compiled: a signal stops at an epoch's end, with a checkpoint
        timed = None if self.compiled else kind.probe(self.state, self.print_fn)
        if timed is not None:
            steps, seconds = timed
            rate = steps / seconds
            left = (len(self.chunks) * kind.num_epochs - self.done) * kind.steps_per_epoch / rate
            self.print_fn(f"{tag}first {steps} {kind.step_field.replace('_', ' ')} (timed on a "
                          f"copy): {runlog.format_count(rate)}/s per run; ~"
                          f"{runlog.format_duration(left)} to go, evaluations aside")
            self.driver.restart_clock()

    def epoch(self, chunk: List[RunSpec], c: int, e: int, tag: str) -> None:
        kind, driver = self.kind, self.driver
        self.state, metrics = driver.timed(
            kind.epoch, self.state, compiling=not self.compiled,
            during_call=None if self.compiled else still_compiling(self.print_fn,
                                                                   "the training epoch"))
        rates = driver.rates(kind.steps_per_epoch * len(chunk))  # real runs, no padding
        made = [(r, self.make_record(r, self.member(metrics, j), e, rates, tag))
                for j, r in enumerate(chunk)
                if kind.records_every_run or r.name not in self.diverged]
        self.state, fields, replaced, lines = kind.between(
            self.state, e, chunk, [m for _, m in made], set(self.diverged))
        for r, m in made:
            m.update(fields.get(r.name, {}))
        records = [self.write_record(r, m) for r, m in made]
        for r in chunk:  # a diverged run replaced: it learns again (and stays counted)
            if r.name in replaced and self.diverged.pop(r.name, None) is not None:
                runlog.write_json(self.folder(r) / runlog.STATUS, {"finished": False})
        total_epochs = len(self.chunks) * kind.num_epochs
        line = kind.progress(e, records, driver.seconds_left(total_epochs - self.done - 1))
        show_progress(self.print_fn, line if line is not None else
                      self.batch_line(chunk, metrics, rates, e, tag),
                      (self.done + 1) / total_epochs)
        for line in lines:
            self.print_fn(f"{tag}{line}")
        self.compiled = True
        driver.arm()  # compiled: a signal stops at an epoch's end, with a checkpoint
        self.done += 1

        def stopped():
            for r in chunk:
                if r.name not in self.diverged:
                    runlog.write_json(self.folder(r) / runlog.STATUS,
                                      {"finished": False, "status": "stopped", "epoch": e})

        counts = {kind.step_field: records[0][kind.step_field]} if kind.lone and records else None
        driver.end_epoch(self.done, self.state,
                         final=c == len(self.chunks) and e == kind.num_epochs, on_stop=stopped,
                         counts=counts)

    def make_record(self, r: RunSpec, metrics: dict, e: int, rates: dict, tag: str) -> dict:
        """Run ``r``'s record of epoch ``e``, not yet written; a divergence stops or freezes
        the run (a run frozen earlier, recording on under ``records_every_run``, stays
        marked)."""
        kind = self.kind
        record = {k: float(v) for k, v in metrics.items()}
        record.update(epoch=e, **{kind.step_field: int(metrics[kind.step_field])}, **rates)
        record = kind.record(record)
        if r.name in self.diverged:
            record["diverged"] = True
            return record
        overflow = int(record.get("physics_overflow", 0)) | int(
            record.get("physics_overflow_eval", 0))
        if overflow:
            self.driver.overflowed(self.folder(r), f"{tag}{r.name}: MuJoCo Warp ran out of "
                                   f"{warp.describe_overflow(overflow)} by epoch {e}")
        where = None
        if int(metrics["nonfinite_step"]) >= 0:
            # Its last line: the evaluation of its last finite parameters.
            where = {self.step_key: int(metrics["nonfinite_step"]), "epoch": e,
                     "quantity": kind.describe_nonfinite(int(metrics["nonfinite_what"]))}
            if kind.stop_on_diverged:
                self.driver.nonfinite(self.folder(r), describe(where))
        skipped = too_many_skipped(self.last.get(r.name, {}), record, kind.max_skipped,
                                   kind.update_field)
        if skipped and kind.stop_on_diverged:
            self.driver.nonfinite(self.folder(r), f"{skipped} at "
                                  f"{self.step_key.replace('_', ' ')} "
                                  f"{int(record[kind.step_field])} (epoch {e})", skipping=True)
        if skipped and where is None:
            where = {self.step_key: int(record[kind.step_field]), "epoch": e,
                     "quantity": f"updates ({skipped})"}
        if where is not None:
            self.diverged[r.name] = where
            record["diverged"] = True
            runlog.write_json(self.folder(r) / runlog.STATUS,
                              {"finished": False, "status": "diverged", **where})
            self.print_fn(f"{tag}{r.name} diverged: {describe(where)}; it stops learning"
                          + (" until the next exploit" if kind.records_every_run else ""))
        return record

    def write_record(self, r: RunSpec, record: dict) -> dict:
        """Written before the checkpoint, so that a checkpoint never runs ahead of the
        records."""
        runlog.append_metrics(self.folder(r), record)
        self.open_logs[r.name].write(record)
        if self.on_record is not None:
            self.on_record(dict(record))
        self.last[r.name] = record
        return record

    def batch_line(self, chunk, metrics, rates, e, tag) -> str:
        kind, driver = self.kind, self.driver
        alive = [j for j, r in enumerate(chunk) if r.name not in self.diverged]
        returns = np.asarray(metrics["eval_return"])[alive]
        scores = [self.last[chunk[j].name]["normalized_score"] for j in alive  # offline runs'
                  if np.isfinite(self.last[chunk[j].name].get("normalized_score", np.nan))]
        # The compiling epoch's rate would be the compiler's: its seconds instead.
        speed = (f"{runlog.format_count(rates['sps'])}/s in all" if self.compiled else
                 f"compiled and ran in {driver.interval_s:.1f}s")
        left = len(self.chunks) * kind.num_epochs - self.done - 1
        return (f"{tag}[{e}/{kind.num_epochs}] {kind.step_field.replace('_', ' ')} "
                f"{runlog.format_count(int(metrics[kind.step_field][0]))} per run, {speed}, "
                f"eval mean {np.mean(returns) if alive else np.nan:.2f} best "
                f"{np.max(returns) if alive else np.nan:.2f}"
                + (f", normalized score mean {np.mean(scores):.1f}" if scores else "")
                + (f" ({len(chunk) - len(alive)} diverged)" if self.diverged else "")
                + (f", left ~{runlog.format_duration(driver.seconds_left(left))}"
                   if driver.intervals else ""))

    def finish(self, chunk: List[RunSpec], wall: Optional[float] = None) -> None:
        """A batch's params.msgpack and status.json, run by run: once its last checkpoint is
        on disk (a run is finished only where a failed write can't undo it)."""
        if wall is None:
            self.driver.writer.wait()
        saved = distributed.to_host(self.kind.saved(self.state))  # a collective; process 0 writes
        for r in chunk:
            self.open_logs.pop(r.name).close()
        for j, r in enumerate(chunk):
            # A diverged run's parameters are its last finite ones (frozen when it diverged).
            params = serialization.msgpack_serialize(
                serialization.to_state_dict(self.member(saved, j)))
            runlog.atomic_write(self.folder(r) / runlog.PARAMS, params)
            if r.name in self.diverged:
                status = {"finished": False, "status": "diverged", **self.diverged[r.name]}
            else:
                status = {"finished": True, "status": "finished",
                          **self.kind.final(self.last.get(r.name, {}))}
                if self.kind.lone:
                    status["wall_s"] = self.driver.wall() if wall is None else wall
            status["params_sha256"] = hashlib.sha256(params).hexdigest()  # --eval checks it
            runlog.write_json(self.folder(r) / runlog.STATUS, status)

    def summary(self, last_state) -> dict:
        kind, root = self.kind, self.root
        table = (kind.summarize(root, self.runs, self.print_fn)
                 if distributed.is_primary() and not kind.lone else [])
        lost = {r.name: run_status(self.folder(r)) for r in self.runs}
        lost = {name: s for name, s in lost.items() if s.get("status") == "diverged"}
        if kind.records_every_run:  # a diverged run replaced since is counted too
            for r in self.runs:
                first = next((m for m in runlog.read_metrics(self.folder(r))
                              if m.get("diverged")), None)
                if r.name not in lost and first is not None:
                    lost[r.name] = {"replaced": True, "epoch": first["epoch"]}
        if not kind.lone:
            runlog.write_json(root / runlog.STATUS, {"finished": True, "wall_s": self.driver.wall(),
                                                     "runs": len(self.runs),
                                                     "diverged": len(lost)})
        distributed.barrier(f"finished {root}")  # no process reads the folder before it is whole
        for step, theirs in sorted(self.driver.writer.spared.items()):
            what = (f"it holds {', '.join(theirs[:3])}{' and more' if len(theirs) > 3 else ''},"
                    f" which gnc_brax did not write" if theirs else
                    "no manifest names it as gnc_brax's (an older version's, or edited)")
            self.print_fn(f"{root / checkpoint.FOLDER / str(step)} is kept past the "
                          f"{self.checkpoints.keep} newest checkpoints: {what}; delete it "
                          f"yourself if you no longer need it")
        last = self.last.get(self.runs[-1].name, {})
        closing = kind.closing(root, last, self.driver.wall())
        if closing is not None:
            self.print_fn(closing)
        else:
            n = len(self.runs)
            self.print_fn(f"{kind.label} finished: {n} run{'s' if n > 1 else ''}, " + (
                f"{len(lost)} diverged: " + "; ".join(f"{k} ({lost_words(s)})"
                                                      for k, s in lost.items())
                if lost else "none diverged") + f"; results in {root}")
        return {"root": str(root), "table": table, "state": last_state, "diverged": sorted(lost),
                "wall_s": self.driver.wall(), "last": dict(self.last)}
