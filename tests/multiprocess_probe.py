"""One of two processes of a ``jax.distributed`` run on localhost (CPU, gloo), each with one
CPU device: ``multiprocess_probe.py PROCESS_ID PORT OUT_DIR``.

1. ``train.py`` with the launch flags trains the tiny env for 2 epochs (only process 0 prints
   and writes the folder; all write the checkpoint together);
2. the run is resumed from that checkpoint with a raised budget, for a third epoch;
3. a 2-seed sweep runs with its run axis split over the two processes.
Prints one JSON line: what this process saw, with digests of the parameters."""
import contextlib
import dataclasses
import hashlib
import io
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import train  # noqa: E402
from gnc_brax import distributed  # noqa: E402

FLAGS = ["--env", "point_mass", "--num_envs", "8", "--batch_size", "64",
         "--grad_updates_per_step", "4", "--hidden_size", "32", "--num_eval_envs", "8",
         "--buffer_size", "4000", "--learning_starts", "200", "--num_evals", "2",
         "--num_timesteps", str(200 + 2 * 5 * 8), "--devices", "all", "--compile_cache", ""]


def digest(tree) -> str:
    import jax
    import numpy as np
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(distributed.to_host(tree)):
        h.update(np.ascontiguousarray(leaf).tobytes())
    return h.hexdigest()


def main():
    process_id, port, out = int(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    launch = ["--coordinator", f"localhost:{port}", "--num_processes", "2",
              "--process_id", str(process_id)]
    import jax
    # The resume compiles the same programs again: a cache in the run's temp folder serves them.
    jax.config.update("jax_compilation_cache_dir", str(out / "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = train.main(FLAGS + launch + ["--out", str(out / "run")])
    from gnc_brax.records.resumed import resumed as resumed_request
    from gnc_brax.run.runner import train_run
    from gnc_brax.sweeps import run_sweep

    r = resumed_request(out / "run", 200 + 3 * 5 * 8)
    config, hyper = r.config, r.hyper
    resumed = train_run(config, hyper, out / "run", resume=r.info, checkpoints=r.checkpoints,
                        print_fn=lambda _: None)
    state = resumed["state"]
    env_leaf = jax.tree_util.tree_leaves(state.env_state)[0]
    sweep = run_sweep(dataclasses.replace(config, devices=1), hyper, [], 2, out / "sweep",
                      print_fn=lambda _: None)
    print(json.dumps({
        "process": jax.process_index(), "processes": jax.process_count(),
        "devices": jax.device_count(), "first_exit_code": code,
        "printed_lines": len(printed.getvalue().splitlines()),
        "env_rows_here": int(env_leaf.addressable_shards[0].data.shape[0]),
        "env_rows": int(env_leaf.shape[0]),
        "policy": digest(state.agent["policy"]), "critic": digest(state.agent["critic"]),
        "metrics": resumed["metrics"],
        "sweep_policy": digest(sweep["state"].agent["policy"]),
        "sweep_seeds": [float(x) for x in
                        distributed.to_host(sweep["state"].agent["policy"])["params"]
                        ["mean"]["Dense_0"]["bias"][:, 0]]}), flush=True)


if __name__ == "__main__":
    main()
