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

from gnc_brax.config import HYPER_DEFAULTS, TrainConfig  # noqa: E402
from gnc_brax.runner import train_run  # noqa: E402

TINY = dict(env="point_mass", num_envs=16, batch_size=128, grad_updates_per_step=8,
            hidden_size=64, num_eval_envs=16, buffer_size=20000, learning_starts=400,
            normalize_obs=False)


def main():
    out = Path(tempfile.mkdtemp())
    short = dict(TINY, num_timesteps=400 + 2 * 3 * 16, num_evals=2)
    quiet = dict(print_fn=lambda _: None)
    # The 1-device run keeps 4 replay rings, as the 4-device run does (one per device), so both
    # draw the same batches.
    one = train_run(TrainConfig(**short, devices=1, replay_shards=4), HYPER_DEFAULTS,
                    out / "one", **quiet)
    four = train_run(TrainConfig(**short, devices=4), HYPER_DEFAULTS, out / "four", **quiet)
    shards_equal = all(
        all(np.array_equal(np.asarray(s.data), np.asarray(leaf.addressable_shards[0].data))
            for s in leaf.addressable_shards)
        for leaf in jax.tree_util.tree_leaves(four["state"].policy_params))
    env_sharded = len(jax.tree_util.tree_leaves(four["state"].env_state)[0].sharding.device_set)
    learn = train_run(TrainConfig(**{**TINY, "num_eval_envs": 8}, num_timesteps=12000,
                                  num_evals=3, devices=4),
                      HYPER_DEFAULTS, out / "learn", **quiet)
    print(json.dumps({"devices": jax.local_device_count(), "one": one["metrics"],
                      "four": four["metrics"], "param_shards_equal": shards_equal,
                      "env_devices": env_sharded,
                      "learn_final": learn["metrics"][-1]["eval_return"]}))


if __name__ == "__main__":
    main()
