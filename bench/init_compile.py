"""Issue 27 part 5: why init is slow to compile, and what ``programs.RUN_ONCE`` gives.

    python bench/init_compile.py humanoid [--num_envs 16] [--json $OUT/init_compile.json]
    python bench/init_compile.py humanoid --parts   # init's parts, each compiled alone

Compiles the run's init and prefill (each in a fresh process, no persistent cache) at XLA's
default backend optimization and at ``RUN_ONCE``, and reports per program: the seconds to
compile, the HLO's size (instructions and fusions: what LLVM optimizes one by one), the seconds
to run it once compiled, and whether the two levels give the same bits. ``--parts`` compiles
init's parts alone instead (the agent's networks and optimizers, the envs' reset with their
start slots, init whole), at the default level, to say which of them the time is; and first
the seconds to build the trainer and to trace and lower each of the run's five programs, the
part of a start-up that is serial (Python's lock) before anything compiles side by side.
"""
import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def hlo_size(hlo: str) -> dict:
    """Instructions and fusions of a compiled program's HLO text."""
    return {"hlo_lines": len(hlo.splitlines()),
            "fusions": len(re.findall(r"^\s*%?\S*fusion\S* = ", hlo, re.M))}


def small_config(env: str, num_envs: int):
    """The run's programs with a small batch and buffer (their compile barely depends on it)."""
    from gnc_brax.config import TrainConfig
    return TrainConfig(env=env, num_envs=num_envs, batch_size=16, num_eval_envs=4,
                       buffer_size=max(1000, 2 * num_envs), learning_starts=max(16, num_envs))


def child(env: str, num_envs: int, level: str) -> dict:
    """One level's compiles in this process (cold: the parent turns the cache off)."""
    import jax
    import numpy as np
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    from gnc_brax.run.programs import RUN_ONCE
    options = RUN_ONCE if level == "run_once" else None
    trainer = make_train(small_config(env, num_envs))
    key, hyper = jax.random.PRNGKey(0), make_hyper("gnc", {})
    out, state = {"level": level, "device": jax.devices()[0].device_kind}, None
    for name in ("init", "prefill"):
        fn = jax.jit(getattr(trainer, name))
        lowered = fn.lower(key, hyper) if name == "init" else fn.lower(state)
        t = time.perf_counter()
        compiled = lowered.compile(options)
        compile_s = time.perf_counter() - t
        hlo = compiled.as_text() or ""
        t = time.perf_counter()
        state = jax.block_until_ready(compiled(key, hyper) if name == "init" else compiled(state))
        out[name] = {"compile_s": round(compile_s, 2), "run_s": round(time.perf_counter() - t, 3),
                     **hlo_size(hlo),
                     "digest": hashlib.sha256(b"".join(
                         np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(state))
                     ).hexdigest()[:16]}
    return out


def parts(env: str, num_envs: int) -> dict:
    """Init's parts, each its own program, compiled cold at the default level."""
    import jax
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    t = time.perf_counter()
    trainer = make_train(small_config(env, num_envs))
    key, hyper = jax.random.PRNGKey(0), make_hyper("gnc", {})
    out = {"level": "parts", "device": jax.devices()[0].device_kind,
           "build_s": round(time.perf_counter() - t, 2), "lower_s": {}}
    t = time.perf_counter()
    init = jax.jit(trainer.init).lower(key, hyper)
    shape = init.out_info
    out["lower_s"]["init"] = round(time.perf_counter() - t, 2)
    for name in ("prefill", "redraw_starts", "train_epoch", "evaluate"):
        t = time.perf_counter()
        jax.jit(getattr(trainer, name)).lower(shape)
        out["lower_s"][name] = round(time.perf_counter() - t, 2)
    for name, lowered in (("agent.init", jax.jit(trainer.agent.init).lower(key, hyper)),
                          ("venv.reset", jax.jit(trainer.venv.reset).lower(key)),
                          ("init", init)):
        t = time.perf_counter()
        hlo = lowered.compile().as_text() or ""
        out[name] = {"compile_s": round(time.perf_counter() - t, 2), **hlo_size(hlo)}
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("env", nargs="?", default="humanoid")
    p.add_argument("--num_envs", type=int, default=16)
    p.add_argument("--json", default="")
    p.add_argument("--parts", action="store_true", help="init's parts, each compiled alone")
    p.add_argument("--child", default="")
    args = p.parse_args()
    if args.child:
        print(json.dumps(parts(args.env, args.num_envs) if args.child == "parts"
                         else child(args.env, args.num_envs, args.child)))
        return
    rows = []
    for level in (("parts",) if args.parts else ("default", "run_once")):
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR="", GNC_BRAX_COMPILE_CACHE="")
        done = subprocess.run([sys.executable, __file__, args.env, "--num_envs",
                               str(args.num_envs), "--child", level], env=env,
                              capture_output=True, text=True)
        if done.returncode:
            sys.exit(done.stderr[-2000:])
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"env": args.env, "num_envs": args.num_envs,
                                                   "rows": rows}, indent=1))
    if args.parts:
        return
    for name in ("init", "prefill"):
        a, b = rows[0][name], rows[1][name]
        print(f"{name}: compile {a['compile_s']:.1f}s -> {b['compile_s']:.1f}s "
              f"({a['compile_s'] / max(b['compile_s'], 1e-9):.1f}x), run {a['run_s']:.3f}s -> "
              f"{b['run_s']:.3f}s, same bits: {a['digest'] == b['digest']}")


if __name__ == "__main__":
    main()
