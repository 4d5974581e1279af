"""A run's compiled programs, compiled side by side: init, prefill, the start-state redraw, the
training epoch and the evaluation.

XLA compiles each program on one thread, and most of a GPU run's start-up is compilation, so
the five compile concurrently (tracing, which holds Python's lock, stays serial). Each accessor
waits only for its own program: the run initializes and prefills while the epoch and the
evaluation compile (on Warp, only once all five are: ``runner.SingleRun.start``).
"""
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Dict, Optional, Sequence

import jax

from gnc_brax.run import interrupts
from gnc_brax.records.compile_times import CompileTimes, compile_counted

NAMES = ("init", "prefill", "redraw_starts", "train_epoch", "evaluate")
HEARTBEAT_FIRST_S, HEARTBEAT_S = 20.0, 25.0  # "still compiling" after 20 s, then every 25 s
# (25, not 30: the line promised within 30 s came 31-35 s apart under a loaded compile)
# Init and prefill run once, so they compile with LLVM's level-1 optimization, which on a CPU is
# faster to compile (a tiny offline init 22 s -> 2.4 s, humanoid's init and prefill 1.3x:
# bench/init_compile.py) and barely slower to run. Its float results are the same maths but may
# round differently from the default level's (humanoid's reset does; point_mass's do not): a
# compile option like any other, the same on every run of a command.
RUN_ONCE = {"xla_backend_optimization_level": 1}
ONCE = ("init", "prefill")
LABELS = {"init": "init", "prefill": "prefill", "redraw_starts": "start-state redraw",
          "train_epoch": "training epoch", "evaluate": "evaluation"}


class CompileWatch:
    """Compiles side by side and says so: a line as each finishes (not when the run first needs
    it), and while any runs past ``HEARTBEAT_FIRST_S`` a line every ``HEARTBEAT_S`` with the
    elapsed time and, where this machine compiled the same program before (``past``), how long
    that took."""

    def __init__(self, print_fn: Callable[[str], None], workers: int,
                 past: Optional[CompileTimes] = None):
        self.print_fn, self.past = print_fn, past
        self.seconds: Dict[str, float] = {}
        self._futures: Dict[str, Future] = {}
        self._reported: set = set()
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=workers,
                                        thread_name_prefix=interrupts.COMPILE_THREADS)

    def submit(self, name: str, lowered, start: float) -> None:
        def compile_it():
            compiled, cache_hit = compile_counted(lowered, RUN_ONCE if name in ONCE else None)
            self.seconds[name] = time.perf_counter() - start
            if self.past is not None and not cache_hit:
                self.past.record(name, self.seconds[name])
            return compiled
        self._futures[name] = self._pool.submit(compile_it)
        self._futures[name].add_done_callback(lambda f: f.exception() or self._report(name))

    def _report(self, name: str) -> None:
        with self._lock:
            if name in self._reported:
                return
            self._reported.add(name)
        self.print_fn(f"compiled the {LABELS[name]} ({self.seconds[name]:.1f}s after "
                      f"compilation started)")

    def start_heartbeat(self, start: float) -> threading.Thread:
        # Read once, before this run's own compiles record theirs.
        before = self.past.earlier() if self.past is not None else {}

        def line(elapsed: float) -> Optional[str]:
            left = [n for n, f in self._futures.items() if not f.done()]
            took = [f"the {LABELS[n]} {before[n]:.0f}s" for n in left if before.get(n)]
            return still_line(f"the {', '.join(LABELS[n] for n in left)}", elapsed,
                              ", ".join(took)) if left else None
        return heartbeat(self._done, self.print_fn, line, start)

    def get(self, name: str):
        """The compiled program, waiting for it if it is still compiling."""
        compiled = self._futures[name].result()
        self._report(name)
        if all(f.done() for f in self._futures.values()):
            self._done.set()
        return compiled

    def abandon(self) -> None:
        """Drops the programs not yet started (an error or a signal before training)."""
        self._done.set()
        self._pool.shutdown(wait=False, cancel_futures=True)


def still_line(what: str, elapsed: float, took: str = "") -> str:
    return (f"still compiling {what} ({elapsed:.0f}s so far: alive"
            + (f"; here before: {took}" if took else "; a MuJoCo robot takes minutes on a CPU")
            + "; XLA's 'Very slow compile?' is only that)")


def heartbeat(done: threading.Event, print_fn: Callable[[str], None],
              line: Callable[[float], Optional[str]], start: float) -> threading.Thread:
    """A daemon thread printing ``line(seconds since start)`` after ``HEARTBEAT_FIRST_S``, then
    every ``HEARTBEAT_S``, until ``done`` is set or ``line`` returns None."""
    def beat():
        wait = HEARTBEAT_FIRST_S
        while not done.wait(wait):
            text = line(time.perf_counter() - start)
            if text is None:
                return
            print_fn(text)
            wait = HEARTBEAT_S
    thread = threading.Thread(target=beat, daemon=True, name="compile-heartbeat")
    thread.start()
    return thread


class still_compiling:
    """``with still_compiling(print_fn, "the training epoch"):`` around a jitted function's
    first call (sweeps and offline runs compile there, not through ``CompileWatch``): the
    same "still compiling" line while the block runs past ``HEARTBEAT_FIRST_S``, then every
    ``HEARTBEAT_S``; nothing once it returns."""

    def __init__(self, print_fn: Callable[[str], None], what: str):
        self.print_fn, self.what = print_fn, what
        self._done = threading.Event()

    def __enter__(self):
        self.thread = heartbeat(self._done, self.print_fn,
                                lambda elapsed: still_line(self.what, elapsed),
                                time.perf_counter())
        return self

    def __exit__(self, *exc):
        self._done.set()
        self.thread.join(1.0)  # a line being printed lands before what the caller prints next
        return False


class Programs:
    """``trainer``'s programs for one run; ``shardings``/``replicated`` place the state and the
    metrics over a data-parallel mesh (None: one device); ``names``: the ones it needs (a
    resume neither inits nor prefills); ``what`` names them for this machine's record of
    compile times ("humanoid gnc"). ``init_shape`` is the state's ShapeDtypeStruct tree,
    known right after init is traced."""

    def __init__(self, trainer, key, hyper, shardings=None, replicated=None,
                 print_fn: Callable[[str], None] = print, names: Sequence[str] = NAMES,
                 what: Optional[str] = None):
        self.watch = CompileWatch(print_fn, len(names), CompileTimes(what) if what else None)
        placed = shardings is not None
        jits = {
            "init": jax.jit(trainer.init, **({"out_shardings": shardings} if placed else {})),
            "prefill": jax.jit(trainer.prefill, donate_argnums=0, **(
                {"in_shardings": (shardings,), "out_shardings": shardings} if placed else {})),
            "redraw_starts": jax.jit(trainer.redraw_starts, donate_argnums=0, **(
                {"in_shardings": (shardings,), "out_shardings": shardings} if placed else {})),
            "train_epoch": jax.jit(trainer.train_epoch, donate_argnums=0, **(
                {"in_shardings": (shardings,), "out_shardings": (shardings, replicated)}
                if placed else {})),
            "evaluate": jax.jit(trainer.evaluate, **(
                {"in_shardings": (shardings,), "out_shardings": replicated} if placed else {})),
        }
        start = time.perf_counter()
        labels = [LABELS[n] if n in ("init", "prefill") else f"the {LABELS[n]}"
                  for n in NAMES if n in names]
        print_fn(f"compiling {', '.join(labels[:-1])} and {labels[-1]} side by side")
        lowered = jits["init"].lower(key, hyper)  # traced even where not compiled: the shapes
        self.init_shape = lowered.out_info
        for name in NAMES:
            if name in names:
                self.watch.submit(name, lowered if name == "init" else
                                  jits[name].lower(self.init_shape), start)
        self.watch.start_heartbeat(start)
        self.seconds = self.watch.seconds
        self.get, self.abandon = self.watch.get, self.watch.abandon
