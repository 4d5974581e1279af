"""A run kind: what ``host_loop.drive`` drives, one class per kind of run.

The host loop does what every run shares, once: the folder claimed, a resume checked, member
folders, records, divergence, checkpoints, signals, the summary. A kind says what differs, by
overriding this base, which is a sweep's: members in ``runs/NAME``, their state with a leading
run axis, a diverged member frozen and counted. The kinds:

- ``runner.SingleRun``: one online run, unvmapped (a vmapped matmul rounds differently and the
  golden records hold a single run's numbers bit for bit), its programs compiled side by side,
  stopped at a divergence;
- ``sweeps.Sweep``: members of (axes x seeds) in vmapped batches; ``sweeps.PopulationSweep``,
  one batch with PBT's exploit between epochs (every member records every epoch);
- ``offline.cli.OfflineRuns``: updates on a dataset, one run (``lone``) or a sweep, its rate
  timed on a copy before a long first epoch.
"""
import contextlib
import time
from pathlib import Path
from typing import List, Optional, Tuple

import jax

from gnc_brax.run import console
from gnc_brax.records.members import RunSpec, root_identity, run_index
from gnc_brax.run.programs import still_compiling


class RunKind:
    label = ""  # "sweep of gnc on hopper", for the lines printed
    num_epochs = 0  # per run
    steps_per_epoch = 0  # per run: env steps online, updates offline
    step_field = "env_steps"  # the record's count of steps
    update_field = "grad_steps"  # the record's count of updates
    lone = False  # one run, written into the root folder itself (no runs/)
    batched = True  # state and metrics carry a leading run axis
    compiles_ahead = False  # ``start`` compiles every program (else the epoch on first call)
    stop_on_diverged = False  # a diverged run stops the job (else it is frozen and counted)
    max_skipped: Optional[float] = None  # under --on_nonfinite skip: the epoch's limit
    records_every_run = False  # a frozen run records on too (PBT may replace it)
    resume_call = "gnc_brax.sweep"  # the Python call that resumes it, where only Python can

    # --- its programs ---------------------------------------------------------------------
    def init(self, keys, hypers):
        raise NotImplementedError

    def prefill(self, state):
        return state

    def epoch(self, state):
        """state -> (state, metrics with a leading run axis where ``batched``)."""
        raise NotImplementedError

    def hypers(self, runs: List[RunSpec]):
        """The (stacked) Hyper of ``runs``."""
        raise NotImplementedError

    def saved(self, state):
        """What params.msgpack keeps."""
        raise NotImplementedError

    def describe_nonfinite(self, mask: int) -> str:
        raise NotImplementedError

    def start(self, keys, hypers, state, wall_offset: float, print_fn, tag: str, first: bool):
        """The batch's state, ready to train: a restored ``state`` as it is, else init and
        prefill (``first``: their compile announced)."""
        if state is not None:
            return state
        t0 = time.perf_counter()
        if first:
            console.doing("tracing and compiling init and prefill")
            print_fn(f"{tag}compiling init and prefill")
        with still_compiling(print_fn, "init and prefill") if first else \
                contextlib.nullcontext():
            state = self.prefill(self.init(keys, hypers))
            jax.block_until_ready(state)
        then = "; compiling the training epoch (the first epoch waits for it)" if first else ""
        print_fn(f"{tag}started in {time.perf_counter() - t0:.1f}s{then}")
        return state

    def probe(self, state, print_fn) -> Optional[Tuple[int, float]]:
        """(steps, seconds) of a short timed run on a copy, before a long first epoch (its rate
        and the ETA at once), its compile under ``still_compiling``; None: no probe."""
        return None

    def between(self, state, epoch: int, chunk, records: List[dict], diverged: set):
        """Between an epoch's records and its checkpoint: (state, {run name: fields added to
        its record}, the diverged runs it replaced, lines to print after the epoch's)."""
        return state, {}, [], []

    # --- its folders and records ----------------------------------------------------------
    def folder(self, root: Path, r: RunSpec) -> Path:
        return root if self.lone else root / "runs" / r.name

    def member(self, tree, j: int):
        """Run ``j``'s part of a batched tree; the tree itself where there is no run axis."""
        return run_index(tree, j) if self.batched else tree

    def placement(self, template, sharding):
        """The restored state's placement: every leaf over the run axis's devices."""
        return None if sharding is None else jax.tree_util.tree_map(lambda _: sharding,
                                                                    template)

    def run_info(self, r: RunSpec) -> dict:
        """Member ``r``'s config.json."""
        raise NotImplementedError

    def identity(self, root_info: dict) -> dict:
        """What its checkpoints record of it (``checkpoint.py``)."""
        return root_identity(root_info)

    def check_resume(self, root: Path, done: int, progress: dict) -> None:
        """Its own checks of a checkpoint about to be resumed (a ConfigError refuses it)."""

    def record(self, record: dict) -> dict:
        return record

    def final(self, record: dict) -> dict:
        """A finished run's status.json fields, from its last record."""
        return {}

    # --- its lines ------------------------------------------------------------------------
    def announce(self, root: Path) -> None:
        """Its first lines, once its folder is held."""

    def progress(self, epoch: int, records: List[dict], seconds_left) -> Optional[str]:
        """An epoch's line from its records (none where every run is frozen); None: the
        batch's line (``HostLoop.batch_line``)."""
        return None

    def summarize(self, root: Path, runs, print_fn) -> list:
        """The table of its runs, printed and returned."""
        return []

    def closing(self, root: Path, last: dict, wall_s: float) -> Optional[str]:
        """Its last line; None: the runs finished and diverged, counted."""
        return None
