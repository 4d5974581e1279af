#!/usr/bin/env python
"""Train GNC or a baseline on a Brax/MJX env: ``python train.py --env humanoid --num_envs 1024``.

Bad input gets one line on stderr and exit code 2 before anything is compiled.
"""
import os
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a == "--eval" or a.startswith("--eval=") for a in argv):
        from gnc_brax.inspection import main as inspect_main  # see what a run learned
        return inspect_main(argv)
    from gnc_brax.run import console  # stdlib only: the heartbeat runs from here on
    if other_process(argv):
        console.mute()  # another process of a multi-process run: process 0 speaks
    console.watch(console.Console())
    console.doing("importing JAX, Brax and MuJoCo")
    try:
        if any(a == "--offline" or a.startswith("--offline=") for a in argv):
            from gnc_brax.offline.cli import main as offline_main
            return offline_main(argv)
        from gnc_brax.compile_cache import use_compile_cache
        from gnc_brax.run.entry import diverged_exit, run_entry
        return run_entry("train.py", lambda: train(argv, diverged_exit, use_compile_cache))
    finally:
        console.doing(None)  # done: nothing more to say (an in-process caller goes on quietly)
        console.mute(False)


def other_process(argv) -> bool:
    """``--process_id N`` with N > 0: not the process that speaks for a multi-process run."""
    for i, a in enumerate(argv):
        if a.startswith("--process_id="):
            return a.split("=", 1)[1] != "0"
        if a == "--process_id" and i + 1 < len(argv):
            return argv[i + 1] != "0"
    return False


def train(argv, diverged_exit, use_compile_cache) -> int:
    from gnc_brax.cli import parse
    args, config, hyper, axes = parse(argv)
    from gnc_brax import distributed
    distributed.initialize(distributed.launch_settings(
        args.coordinator, args.num_processes, args.process_id))
    if args.list_envs:
        from envs import list_envs
        print(list_envs())
        return 0
    use_compile_cache(args.compile_cache)
    # Process 0 speaks for a multi-process run.
    from gnc_brax.run import console
    if not distributed.is_primary():
        console.mute()
    console.doing("building the env")
    print_fn = console.watch(console.Console()) if distributed.is_primary() else (
        lambda line: None)
    try:
        return train_or_resume(args, config, hyper, axes, print_fn, diverged_exit)
    finally:
        getattr(print_fn, "close", lambda: None)()


def train_or_resume(args, config, hyper, axes, print_fn, diverged_exit) -> int:
    from gnc_brax.cli import checkpoint_schedule, default_out
    if args.resume is not None:
        from gnc_brax.records.resumed import resumed
        r = resumed(args.resume, args.num_timesteps, env=args.env)  # --env: named again
        if r.kind == "offline":
            from gnc_brax.offline.cli import resume_offline
            return diverged_exit(resume_offline(r, print_fn=print_fn))
        if r.kind == "sweep":
            from gnc_brax.sweeps import run_sweep
            return diverged_exit(run_sweep(
                r.config, r.hyper, r.axes, r.seeds, args.resume, runs_per_batch=r.runs_per_batch,
                resume=r.info, checkpoints=r.checkpoints, print_fn=print_fn,
                pbt_every=r.pbt_every, env=r.env))
        from gnc_brax.run.runner import train_run
        train_run(r.config, r.hyper, args.resume, resume=r.info, checkpoints=r.checkpoints,
                  print_fn=print_fn, env=r.env)
        return 0
    if axes is not None:
        from gnc_brax.sweeps import run_sweep
        return diverged_exit(run_sweep(
            config, hyper, axes, args.seeds, args.out or default_out(config, True),
            runs_per_batch=args.runs_per_batch, overwrite=args.overwrite,
            checkpoints=checkpoint_schedule(args), print_fn=print_fn, loggers=args.logger,
            pbt_every=args.pbt_every))
    from gnc_brax.run.runner import train_run
    train_run(config, hyper, args.out or default_out(config), overwrite=args.overwrite,
              checkpoints=checkpoint_schedule(args), print_fn=print_fn, loggers=args.logger)
    return 0


if __name__ == "__main__":
    from gnc_brax.run import interrupts  # first: Ctrl-C is safe from the imports on
    interrupts.install("train.py")
    sys.exit(interrupts.finish(main()))
