"""A run's compiled programs, compiled side by side: init, prefill, the start-state redraw, the
training epoch and the evaluation.

XLA compiles each program on one thread, and most of a GPU run's start-up is compilation, so
the four compile concurrently (tracing, which holds Python's lock, stays serial). Each accessor
waits only for its own program: the run initializes and prefills while the epoch compiles, and
trains its first epoch while the evaluation compiles.
"""
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Dict, Sequence

import jax

from gnc_brax.run import interrupts

NAMES = ("init", "prefill", "redraw_starts", "train_epoch", "evaluate")
HEARTBEAT_FIRST_S, HEARTBEAT_S = 20.0, 30.0  # "still compiling" after 20 s, then every 30 s
LABELS = {"init": "init", "prefill": "prefill", "redraw_starts": "start-state redraw",
          "train_epoch": "training epoch", "evaluate": "evaluation"}


class Programs:
    """``trainer``'s programs for one run; ``shardings``/``replicated`` place the state and the
    metrics over a data-parallel mesh (None: one device); ``names``: the ones it needs (a
    resume neither inits nor prefills). ``init_shape`` is the state's ShapeDtypeStruct tree,
    known right after init is traced."""

    def __init__(self, trainer, key, hyper, shardings=None, replicated=None,
                 print_fn: Callable[[str], None] = print, names: Sequence[str] = NAMES):
        self.print_fn = print_fn
        self.seconds: Dict[str, float] = {}
        self._futures: Dict[str, Future] = {}
        self._reported: set = set()
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=len(names),
                                        thread_name_prefix=interrupts.COMPILE_THREADS)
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
                self._submit(name, lowered if name == "init" else
                             jits[name].lower(self.init_shape), start)
        self._done = threading.Event()
        threading.Thread(target=self._heartbeat, args=(start,), daemon=True,
                         name="compile-heartbeat").start()

    def _submit(self, name: str, lowered, start: float) -> None:
        def compile_it():
            compiled = lowered.compile()
            self.seconds[name] = time.perf_counter() - start
            return compiled
        self._futures[name] = self._pool.submit(compile_it)
        self._futures[name].add_done_callback(lambda f: f.exception() or self._report(name))

    def _report(self, name: str) -> None:
        """Its line, once, when it finishes (not when the run first needs it)."""
        with self._lock:
            if name in self._reported:
                return
            self._reported.add(name)
        self.print_fn(f"compiled the {LABELS[name]} ({self.seconds[name]:.1f}s after "
                      f"compilation started)")

    def _heartbeat(self, start: float) -> None:
        """While a compile goes on past ``HEARTBEAT_FIRST_S``, a line every ``HEARTBEAT_S``:
        a long compile (minutes for a humanoid on a CPU) is not a hang."""
        wait = HEARTBEAT_FIRST_S
        while not self._done.wait(wait):
            left = [LABELS[n] for n, f in self._futures.items() if not f.done()]
            if not left:
                return
            self.print_fn(f"still compiling the {', '.join(left)} "
                          f"({time.perf_counter() - start:.0f}s so far: alive; a MuJoCo robot "
                          f"takes minutes on a CPU, and XLA's 'Very slow compile?' is only that)")
            wait = HEARTBEAT_S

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
