"""What checkpoints cost a run: wall clock against compute, with writes every epoch made
synchronously (the old way) or in the background (``checkpoint.Writer``), and by wall clock.

    python bench/checkpoint_cost.py --obs_size 244 --action_size 17 --capacity 1000000

The state is a replay buffer of the given shape filled with random numbers (a full buffer:
zeros would compress) plus a small parameter tree; an "epoch" is a jitted computation of about
``--epoch_s`` seconds that touches the buffer and donates it, as the training epoch does. Also
reports the size on disk and the restore seconds of one checkpoint.
"""
import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs_size", type=int, default=244)  # humanoid
    p.add_argument("--action_size", type=int, default=17)
    p.add_argument("--capacity", type=int, default=1_000_000)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--epoch_s", type=float, default=4.0, help="compute seconds per epoch")
    p.add_argument("--dir", default=None, help="where to write (default: a temp folder)")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    from gnc_brax import replay
    from gnc_brax.records import checkpoint

    buf = replay.init(args.capacity, args.obs_size, args.action_size)
    keys = iter(jax.random.split(jax.random.PRNGKey(0), 16))
    buf = jax.tree_util.tree_map(
        lambda x: jax.random.normal(next(keys), x.shape, x.dtype) if x.ndim else x, buf)
    state = {"replay": buf, "params": jax.random.normal(next(keys), (512, 512))}
    nbytes = sum(x.nbytes for x in jax.tree_util.tree_leaves(state))

    def busy(s, n):
        w = jax.lax.fori_loop(0, n, lambda _, w: jnp.tanh(w @ w) / 512.0 + w, s["params"])
        obs = s["replay"].data.obs
        obs = obs.at[0].set(obs[0] + w[0, :1])  # the buffer changes every epoch
        return {"replay": s["replay"].replace(data=s["replay"].data.replace(obs=obs)),
                "params": w}

    epoch = jax.jit(busy, static_argnums=1, donate_argnums=0)
    # Calibrate the loop count to about --epoch_s.
    n, dt = 8, 0.0
    while dt < args.epoch_s / 4:
        n *= 2
        state = jax.block_until_ready(epoch(state, n))  # compiles this n
        t = time.perf_counter()
        state = jax.block_until_ready(epoch(state, n))
        dt = time.perf_counter() - t
    n = max(1, int(n * args.epoch_s / dt))
    state = jax.block_until_ready(epoch(state, n))

    root = Path(args.dir or tempfile.mkdtemp(prefix="ckpt_cost_"))
    results = {"device": jax.devices()[0].device_kind, "state_gib": nbytes / 2**30,
               "settings": vars(args), "modes": {}}

    def run(mode: str):
        nonlocal state
        folder = root / mode
        shutil.rmtree(folder, ignore_errors=True)
        schedule = checkpoint.Schedule(every=None if mode == "by_time" else 1)
        compute, held = 0.0, []
        start = last = time.perf_counter()
        with checkpoint.Writer(folder, keep=2) as writer:
            for i in range(1, args.epochs + 1):
                t = time.perf_counter()
                state = jax.block_until_ready(epoch(state, n))
                compute += time.perf_counter() - t
                if mode != "none" and schedule.due(i, time.perf_counter() - last,
                                                   final=i == args.epochs):
                    h = writer.save(i, state, {"epoch": i})
                    if mode == "sync":
                        t = time.perf_counter()
                        writer.wait()
                        h += time.perf_counter() - t
                    held.append(h)
                    last = time.perf_counter()
            t = time.perf_counter()
        drain = time.perf_counter() - t  # leaving the Writer waits for the last write
        wall = time.perf_counter() - start
        out = {"wall_s": wall, "compute_s": compute, "wall_over_compute": wall / compute,
               "writes": len(held), "held_s_per_write": sum(held) / max(len(held), 1),
               "final_drain_s": drain}
        if held:
            out["size_on_disk_gib"] = checkpoint.size_on_disk(folder, args.epochs) / 2**30
        results["modes"][mode] = out
        print(f"{mode:>8}: wall {wall:6.1f}s / compute {compute:6.1f}s = {wall / compute:.3f}x, "
              f"{len(held)} writes, held {out['held_s_per_write']:.2f}s per write, "
              f"final drain {drain:.2f}s", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))

    print(f"{results['device']}: state {nbytes / 2**30:.2f} GiB, epoch ~{args.epoch_s}s, "
          f"{args.epochs} epochs", flush=True)
    for mode in ("none", "sync", "async", "by_time"):
        run(mode)
    template = jax.eval_shape(lambda: state)
    t = time.perf_counter()
    restored, _, _ = checkpoint.restore(root / "async", template, {})
    jax.block_until_ready(restored)
    results["restore_s"] = time.perf_counter() - t
    results["size_on_disk_gib"] = results["modes"]["async"]["size_on_disk_gib"]
    print(f"restore {results['restore_s']:.1f}s, {results['size_on_disk_gib']:.2f} GiB on disk")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    if not args.dir:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
