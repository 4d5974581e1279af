"""The training epoch with replay sampling as one plain gather (ours) and as the vmapped gather of
the [1, rows, ...] view it replaced, side by side in one process: seconds per epoch, env steps/s,
and the replay-sized copies XLA put into each compiled epoch (that gather made it copy the whole
buffer on every env step).

    python bench/replay_gather.py --env humanoid --num_envs 1024 --json $OUT/replay_gather.json
"""
import argparse
import json
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def vmapped_sample_many(state, key, num_batches, batch_size, shards=1):
    """replay.sample_many before 2026-12-24: the block view's gather even for one shard."""
    import jax
    import jax.numpy as jnp
    from gnc_brax.replay import _blocks
    per = batch_size // shards
    idx = jax.random.randint(key, (shards, num_batches * per), 0, state.size)
    take = jax.vmap(lambda buf, i: jnp.take(buf, i, axis=0))

    def one(buf):
        rows = take(_blocks(buf, shards), idx).reshape((shards, num_batches, per) + buf.shape[1:])
        return jnp.swapaxes(rows, 0, 1).reshape((num_batches, batch_size) + buf.shape[1:])
    return jax.tree_util.tree_map(one, state.data)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="humanoid")
    p.add_argument("--num_envs", type=int, default=1024)
    p.add_argument("--batch_size", type=int, default=512)
    p.add_argument("--grad_updates_per_step", type=int, default=8)
    p.add_argument("--steps_per_epoch", type=int, default=200)
    p.add_argument("--buffer_size", type=int, default=1_000_000)
    p.add_argument("--hidden_size", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--impl", default="jax", help="MJX's implementation (the gather is physics-free)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    import jax
    import jax.numpy as jnp
    from gnc_brax import replay
    from gnc_brax.config import TrainConfig, make_hyper
    from gnc_brax.loop import make_train

    n = args.steps_per_epoch
    config = TrainConfig(env=args.env, num_envs=args.num_envs, batch_size=args.batch_size,
                         grad_updates_per_step=args.grad_updates_per_step,
                         buffer_size=args.buffer_size, learning_starts=8192, steps_per_epoch=n,
                         num_timesteps=8192 + 4 * n * args.num_envs, num_evals=4,
                         hidden_size=args.hidden_size, impl=args.impl)
    ours = replay.sample_many
    result = {"device": jax.devices()[0].device_kind, "settings": vars(args), "variants": {}}
    programs = {}
    for name, sampler in (("plain gather (ours)", ours), ("vmapped gather (before)",
                                                        vmapped_sample_many)):
        replay.sample_many = sampler  # the loop calls replay.sample_many at trace time
        trainer = make_train(config)  # a fresh trainer: its own jit cache
        state = jax.jit(trainer.prefill)(jax.jit(trainer.init)(jax.random.PRNGKey(0),
                                                               make_hyper("gnc", {})))
        cap = state.replay.data.reward.shape[0]
        start = time.perf_counter()
        epoch = jax.jit(trainer.train_epoch, donate_argnums=0).lower(state).compile()
        compile_s = time.perf_counter() - start
        copies = len(re.findall(rf"= f32\[(1,)?{cap}(,\d+)?\]\{{[^}}]*\}} copy\(",
                                epoch.as_text()))
        state, _ = epoch(state)  # warm-up
        jax.block_until_ready(state)
        programs[name] = [epoch, state, float("inf")]
        result["variants"][name] = {"replay_sized_copies": copies, "compile_s": compile_s}
        print(f"{name}: compiled in {compile_s:.0f} s, {copies} replay-sized copies", flush=True)
    replay.sample_many = ours
    for _ in range(args.repeats):  # interleaved, so both see the same machine
        for name, entry in programs.items():
            t0 = time.perf_counter()
            entry[1], _ = entry[0](entry[1])
            jax.block_until_ready(entry[1])
            entry[2] = min(entry[2], time.perf_counter() - t0)
    for name, (_, _, best) in programs.items():
        v = result["variants"][name]
        v.update(epoch_s=best, env_steps_per_s=n * args.num_envs / best)
        print(f"{name:26s} epoch {best:7.3f} s  {n * args.num_envs / best:10.0f} env steps/s  "
              f"replay-sized copies {v['replay_sized_copies']}  (compile {v['compile_s']:.0f} s)",
              flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    a, b = (result["variants"][k]["epoch_s"] for k in result["variants"])
    print(f"{result['device']}: {args.env}, {args.num_envs} envs: the plain gather's epoch is "
          f"{b / a:.2f}x as fast")


if __name__ == "__main__":
    main()
