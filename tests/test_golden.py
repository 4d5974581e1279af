"""Every algorithm's fixed-seed tiny run, online and offline, gives the numbers recorded in
``tests/golden/tiny_runs.json`` bit for bit: a refactoring that changes any computation (an
operation's order, a key split, a default) fails here.

The runs go through ``train.py``'s main, the interface that outlives any redesign; the record
is every metric of every epoch except the wall-clock ones, and a checksum of the final
parameters. Recorded on CPU (x86-64, XLA's CPU backend) with

    python tests/test_golden.py --record

Only rerecord for a change that is meant to change the numbers, and say so in the commit.

The suite compiles with XLA's CPU fusion emitters off (``tests/conftest.py``), which rounds a
few operations differently: ``tiny_runs.json`` holds the runs under XLA's defaults (recorded
before the issue-13 redesign; CI checks it with GNC_BRAX_XLA_DEFAULTS=1) and
``tiny_runs.fast_compile.json`` the same runs under the suite's flag (recorded at a commit
that passed the first).
"""
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"
GOLDEN = Path(__file__).parent / "golden" / (
    "tiny_runs.fast_compile.json" if FAST_COMPILE in os.environ.get("XLA_FLAGS", "")
    else "tiny_runs.json")
CLOCK = {"wall_s", "epoch_s", "sps", "compute_sps", "checkpoint_s", "compile_s",
         "updates_per_s"}
ONLINE = ["--env", "point_mass", "--num_envs", "4", "--num_timesteps", "96", "--num_evals", "2",
          "--batch_size", "16", "--grad_updates_per_step", "2", "--learning_starts", "16",
          "--hidden_size", "16", "--critic_layers", "1", "--policy_layers", "1",
          "--num_eval_envs", "2", "--episode_length", "10", "--buffer_size", "64",
          "--compile_cache", ""]
OFFLINE = ["--env", "point_mass", "--num_updates", "8", "--eval_every", "4", "--batch_size", "8",
           "--hidden_size", "16", "--num_eval_envs", "2", "--episode_length", "10",
           "--compile_cache", ""]


def replaced(argv, **values):
    """``argv`` with the values of the named flags replaced."""
    argv = list(argv)
    for name, value in values.items():
        argv[argv.index(f"--{name}") + 1] = str(value)
    return argv


# The same programs with many more epochs (the epoch's length is unchanged, so the session's
# compile cache serves them): runs long enough to be signalled mid-training.
LONG_ONLINE = replaced(ONLINE, num_timesteps=16 + 40 * 400, num_evals=400)
LONG_OFFLINE = replaced(OFFLINE, num_updates=40000)
RUNS = {
    "gnc": ["--algo", "gnc"],
    "gnc-vp": ["--algo", "gnc-vp", "--normalize_obs", "true"],
    "gnc-pr:diag": ["--algo", "gnc-pr", "--pr_gradient", "diag", "--policy", "paper"],
    "sac:learn_alpha": ["--algo", "sac", "--learn_alpha", "true"],
    "td3": ["--algo", "td3"],
    "ddpg": ["--algo", "ddpg"],
    "offline:gnc-bc": ["--algo", "gnc-bc"],
    "offline:td3-bc": ["--algo", "td3-bc"],
    "offline:iql": ["--algo", "iql", "--reward_scale", "1"],
    "offline:bcq": ["--algo", "bcq", "--vae_hidden_size", "16", "--num_samples", "2"],
}


def tiny_dataset(path: Path) -> Path:
    """64 transitions of point_mass-shaped noise, written in D4RL's layout with h5py alone."""
    import h5py
    rng = np.random.default_rng(0)
    n = 64
    arrays = dict(observations=rng.normal(size=(n, 4)), actions=rng.uniform(-1, 1, (n, 2)),
                  rewards=rng.uniform(0, 1, n), next_observations=rng.normal(size=(n, 4)))
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[k] = v.astype(np.float32)
        f["terminals"] = rng.uniform(size=n) < 0.05
        f["timeouts"] = (np.arange(n) % 16) == 15
    return path


# What a run learned; an online run's file may also hold what an algorithm keeps beside it.
ONLINE_PARAMS = ("policy", "critic", "target_critic", "normalizer")


def params_checksum(path: Path, online: bool) -> str:
    from flax import serialization
    tree = serialization.msgpack_restore(path.read_bytes())
    if online:
        tree = {k: tree[k] for k in ONLINE_PARAMS}
    digest = hashlib.sha256()

    def visit(prefix, node):
        if isinstance(node, dict):
            for k in sorted(node):
                visit(f"{prefix}/{k}", node[k])
        else:
            digest.update(prefix.encode())
            digest.update(np.ascontiguousarray(np.asarray(node)).tobytes())

    visit("", tree)
    return digest.hexdigest()


def run(name: str, workdir: Path) -> dict:
    sys.path.insert(0, str(ROOT))
    import train
    out = workdir / name.replace(":", "_")
    argv = RUNS[name] + ["--out", str(out)]
    if name.startswith("offline:"):
        argv = ["--offline", str(tiny_dataset(workdir / "tiny.hdf5"))] + OFFLINE + argv
    else:
        argv = ONLINE + argv
    assert train.main(argv) == 0, name
    from gnc_brax import runlog
    metrics = [{k: v for k, v in m.items() if k not in CLOCK} for m in runlog.read_metrics(out)]
    return {"metrics": metrics, "params_sha256": params_checksum(out / runlog.PARAMS,
                                                       online=not name.startswith("offline:"))}


def recorded() -> dict:
    return json.loads(GOLDEN.read_text())


@pytest.mark.parametrize("name", list(RUNS))
def test_tiny_run_is_bit_exact(name, tmp_path):
    want = recorded()[name]
    got = json.loads(json.dumps(run(name, tmp_path)))  # the same float round trip as the file
    for epoch, (w, g) in enumerate(zip(want["metrics"], got["metrics"]), 1):
        # Every recorded metric, bit for bit (NaN equals NaN); metrics added since may be new.
        changed = {k: (w[k], g.get(k)) for k in w
                   if not (w[k] == g.get(k) or (w[k] != w[k] and g.get(k) != g.get(k)))}
        assert not changed, f"{name}, epoch {epoch}: (recorded, now) {changed}"
    assert len(want["metrics"]) == len(got["metrics"]), name
    assert got["params_sha256"] == want["params_sha256"], f"{name}: final parameters differ"


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        result = {name: run(name, Path(tmp)) for name in RUNS}
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(f"recorded {len(result)} runs in {GOLDEN}")
