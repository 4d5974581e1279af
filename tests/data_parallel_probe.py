"""Run in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4 (the flag must be
set before JAX starts): a 4-device data-parallel run against the 1-device run of the same global
settings, and a longer 4-device run that must learn. Prints one JSON line."""
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from gnc_brax.config import TrainConfig, default_hyper  # noqa: E402
from gnc_brax.run.runner import train_run  # noqa: E402

TINY = dict(env="point_mass", num_envs=16, batch_size=128, grad_updates_per_step=8,
            hidden_size=64, num_eval_envs=16, buffer_size=20000, learning_starts=400,
            normalize_obs=False)
HYPER = default_hyper("gnc")  # TrainConfig's default algo


def replay_collectives(config) -> dict:
    """Collectives in the compiled 4-device epoch: how many move replay-sized arrays (a
    sharded ring must stay local), and whether an all-reduce carries the gradients."""
    import re
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    from gnc_brax.run.runner import data_parallel_sharding
    trainer = make_train(config)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), make_hyper(config.algo, {}))
    shardings, same = data_parallel_sharding(template, 4)
    text = jax.jit(trainer.epoch, in_shardings=(shardings,), out_shardings=(shardings, same)
                   ).lower(template).compile().as_text()
    rows = trainer.schedule.buffer_capacity
    lines = [l for l in text.splitlines()
             if re.search(r" (all-gather|all-to-all|collective-permute|all-reduce)(-start)?\(", l)]
    hidden = template.agent["critic"]["params"]["Dense_1"]["kernel"].shape  # [critics, h, h]
    return {"replay_sized_collectives": sum(f"[{rows}" in l for l in lines),
            "gradient_all_reduce": any(" all-reduce" in l and
                                       f"[{','.join(map(str, hidden))}]" in l for l in lines)}


def per_device_copies(tree):
    """Every device's own copy of the trained (replicated) parameters, gathered to the host:
    inside shard_map each device hands over the buffer it trained, stacked on a device axis,
    so copies that had drifted apart would differ here."""
    from jax.sharding import PartitionSpec
    mesh = jax.tree_util.tree_leaves(tree)[0].sharding.mesh
    gather = jax.jit(jax.shard_map(lambda t: jax.tree_util.tree_map(lambda x: x[None], t),
                                   mesh=mesh, in_specs=PartitionSpec(),
                                   out_specs=PartitionSpec(mesh.axis_names[0]),
                                   check_vma=False))
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(gather(tree)))]


def main():
    out = Path(tempfile.mkdtemp())
    # The HLO check below compiles the 4-device epoch again: a cache serves it.
    jax.config.update("jax_compilation_cache_dir", str(out / "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    short = dict(TINY, num_timesteps=400 + 2 * 3 * 16, num_evals=2)
    quiet = dict(print_fn=lambda _: None)
    # The 1-device run keeps 4 replay rings, as the 4-device run does (one per device), so both
    # draw the same batches.
    one = train_run(TrainConfig(**short, devices=1, replay_shards=4), HYPER,
                    out / "one", **quiet)
    four = train_run(TrainConfig(**short, devices=4), HYPER, out / "four", **quiet)
    trained = (four["state"].agent["policy"], four["state"].agent["critic"])
    copies = per_device_copies(trained)
    params_equal = all(np.array_equal(leaf[d], leaf[0]) for leaf in copies
                       for d in range(len(leaf)))
    # The same gather on a "replicated" array whose device buffers were planted apart.
    leaf = jax.tree_util.tree_leaves(trained)[0]
    planted = jax.make_array_from_single_device_arrays(leaf.shape, leaf.sharding, [
        jax.device_put(np.asarray(leaf) + d, dev)
        for d, dev in enumerate(leaf.sharding.mesh.devices.flat)])
    sees_drift = not np.array_equal(*per_device_copies(planted)[0][[0, 3]])
    env_sharded = len(jax.tree_util.tree_leaves(four["state"].env_state)[0].sharding.device_set)
    collectives = replay_collectives(TrainConfig(**short, devices=4))
    learn = train_run(TrainConfig(**{**TINY, "num_eval_envs": 8}, num_timesteps=12000,
                                  num_evals=3, devices=4),
                      HYPER, out / "learn", **quiet)
    print(json.dumps({"devices": jax.local_device_count(), "one": one["metrics"],
                      "four": four["metrics"], "device_copies": len(copies[0]),
                      "params_equal_across_devices": params_equal,
                      "gather_sees_planted_drift": sees_drift,
                      "env_devices": env_sharded,
                      "learn_final": learn["metrics"][-1]["eval_return"], **collectives}))


if __name__ == "__main__":
    main()
