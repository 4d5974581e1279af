"""One training epoch under ``jax.profiler``: the device's time by kind of op, and its idle time.

    python bench/epoch_profile.py --env humanoid --num_envs 1024 --batch_size 512 \
        --grad_updates_per_step 8 --json $OUT/epoch_profile.json

Issue 51 part 5 asks what the epoch's "rest" (``bench/breakdown.py``: the time its stages do not
account for) is on a GPU, where it is not the CPU's replay copy. The epoch is compiled and run
once, then traced once; the trace (``jax.profiler.ProfileData``, no TensorBoard needed) is read
back here. Every op the device ran is summed by name with its numeric suffix dropped
(``loop_add_fusion.12`` -> ``loop_add_fusion``), and the device's busy time is set against the
epoch's wall clock: what the device never ran is host round-trips and launch gaps. Meant for a
GPU: on a CPU the only plane is the host's, where Python frames and XLA's thunks nest.
"""
import argparse
import collections
import json
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import epoch_job  # noqa: E402 (bench/, this script's folder)


def device_events(xspace_path: str):
    """(plane name, op name, duration ns, start ns) of every op on the busiest device plane."""
    from jax.profiler import ProfileData
    data = ProfileData.from_file(xspace_path)
    planes = {}
    for plane in data.planes:
        lines = list(plane.lines)
        # A GPU plane holds "XLA Ops" beside stream lines of the same kernels: count one.
        if plane.name.startswith("/device:") and any(x.name == "XLA Ops" for x in lines):
            lines = [x for x in lines if x.name == "XLA Ops"]
        events = [(e.name, e.duration_ns, e.start_ns) for x in lines for e in x.events]
        if events:
            planes[plane.name] = events
    devices = [p for p in planes if p.startswith("/device:")]
    name = max(devices or planes, key=lambda p: sum(e[1] for e in planes[p]))
    return name, planes[name]


def busy_ns(events) -> float:
    """Nanoseconds covered by at least one event (overlaps counted once)."""
    total, end = 0.0, -1.0
    for _, dur, start in sorted(events, key=lambda e: e[2]):
        if start + dur > end:
            total += start + dur - max(start, end)
            end = start + dur
    return total


def main():
    p = argparse.ArgumentParser()
    epoch_job.add_flags(p)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--json", default=None)
    args = p.parse_args()

    import jax
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train

    n = args.steps_per_epoch
    config = epoch_job.config_of(args)
    trainer = make_train(config)
    say = lambda what: print(f"[{time.strftime('%H:%M:%S')}] {what}", flush=True)
    say("building")  # progress lines, so a call cut off at its limit shows where it stood
    state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0),
                                                           make_hyper(config.algo, {})))
    epoch = jax.jit(trainer.epoch)
    say("compiling the epoch")
    state = jax.block_until_ready(epoch(state))[0]  # compiled and warmed up
    start = time.perf_counter()
    state = jax.block_until_ready(epoch(state))[0]
    untraced_s = time.perf_counter() - start
    say(f"one epoch {untraced_s:.3f} s untraced; tracing one")
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            start = time.perf_counter()
            state = jax.block_until_ready(epoch(state))[0]
            traced_s = time.perf_counter() - start
        path = str(next(Path(folder).rglob("*.xplane.pb")))
        say(f"reading the trace ({Path(path).stat().st_size / 2**20:.0f} MiB)")
        plane, events = device_events(path)

    by_kind = collections.defaultdict(lambda: [0.0, 0])
    for name, dur, _ in events:
        kind = by_kind[re.sub(r"[.:]\d+$", "", name)]
        kind[0] += dur / 1e9
        kind[1] += 1
    busy_s = busy_ns(events) / 1e9
    summed_s = sum(v[0] for v in by_kind.values())
    device = jax.devices()[0].device_kind
    print(f"\n{device}: {args.algo} on {args.env}, {args.num_envs} envs, one epoch of {n} env "
          f"steps; wall {untraced_s:.3f} s untraced, {traced_s:.3f} s traced; plane {plane}")
    print(f"device busy {busy_s:.3f} s ({busy_s / traced_s:.1%} of the traced wall), idle "
          f"{traced_s - busy_s:.3f} s; ops summed {summed_s:.3f} s over {len(events)} launches")
    print(f"{'op (suffix dropped)':<60} {'s':>8} {'share':>7} {'launches':>9}")
    ranked = sorted(by_kind.items(), key=lambda kv: -kv[1][0])
    for name, (sec, count) in ranked[:args.top]:
        print(f"{name[:60]:<60} {sec:>8.3f} {sec / summed_s:>7.1%} {count:>9d}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "device": device, "settings": vars(args), "plane": plane,
            "epoch_untraced_s": untraced_s, "epoch_traced_s": traced_s, "device_busy_s": busy_s,
            "ops_summed_s": summed_s, "launches": len(events),
            "ops": [{"op": k, "s": v[0], "launches": v[1]} for k, v in ranked[:200]]}, indent=1))


if __name__ == "__main__":
    main()
