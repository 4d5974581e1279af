"""Every algorithm's fixed-seed tiny run, online and offline, checked against recorded numbers
in two ways, because float32 results are equal bit for bit on one machine but not across CPUs
(XLA's CPU code generation follows the host: AVX-512 and AVX2 round reductions differently).

* ``test_tiny_run_matches_the_reference`` (every machine): every metric of every epoch and a
  summary of the final parameters (sum and L2 norm per array) within ``RTOL``/``ATOL`` of
  ``golden/reference.json``. The runs are ~40 updates long, too short for rounding to grow
  past that: an Intel AVX-512 and an AMD AVX2 host differed by at most 6e-6 relative (README,
  "Tests"), while a planted bug (a flipped sign, a dropped mask) moves them by 1e-3 or more.
* ``test_tiny_run_is_bit_exact_on_this_machine``: the same runs bit for bit (metrics and a
  sha256 of the parameters) against the record made on a machine like this one, picked by
  ``machine_key()`` (CPU vendor, family, model and vector ISA; the locked package versions;
  XLA_FLAGS), from ``golden/exact/``. Any change of computation (an operation's order, a key
  split, a default) fails it. With no record for this machine it is skipped, saying how to
  make one; ``test_the_record_for_this_machine_is_picked`` checks the picking.

The online runs train on ``point_mass_edge``, whose episodes terminate within a few steps, so a
dropped terminal mask changes the numbers. The runs go through ``train.py``'s main, the
interface that outlives any redesign. Record after a change that is meant to change the numbers
(and say so in the commit), on a machine installed from ``constraints.txt``:

    python tests/test_golden.py --record              # this machine's exact records (both XLA flag sets)
    python tests/test_golden.py --record --reference  # ... and the cross-machine reference
"""
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# One worker runs this module: each run is made once and serves both of its checks.
pytestmark = pytest.mark.xdist_group("golden")

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).parent / "golden"
REFERENCE = GOLDEN / "reference.json"
EXACT = GOLDEN / "exact"
FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"  # the suite's flag (tests/conftest.py)
RTOL, ATOL = 1e-4, 1e-6
CLOCK = {"wall_s", "epoch_s", "sps", "compute_sps", "checkpoint_s", "compile_s",
         "updates_per_s"}
# The packages whose versions decide the numbers (constraints.txt pins them for CI).
NUMERIC_PACKAGES = ("jax", "jaxlib", "numpy", "flax", "optax", "brax", "mujoco", "mujoco-mjx")
ONLINE = ["--env", "point_mass_edge", "--num_envs", "4", "--num_timesteps", "96",
          "--num_evals", "2", "--batch_size", "16", "--grad_updates_per_step", "2",
          "--learning_starts", "16", "--hidden_size", "16", "--critic_layers", "1",
          "--policy_layers", "1", "--num_eval_envs", "2", "--episode_length", "10",
          "--buffer_size", "64", "--compile_cache", ""]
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


def params_leaves(path: Path, online: bool) -> dict:
    from flax import serialization
    tree = serialization.msgpack_restore(path.read_bytes())
    if online:
        tree = {k: tree[k] for k in ONLINE_PARAMS}
    leaves = {}

    def visit(prefix, node):
        if isinstance(node, dict):
            for k in sorted(node):
                visit(f"{prefix}/{k}", node[k])
        else:
            leaves[prefix] = np.ascontiguousarray(np.asarray(node))

    visit("", tree)
    return leaves


def params_checksum(leaves: dict) -> str:
    digest = hashlib.sha256()
    for prefix, array in leaves.items():
        digest.update(prefix.encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def params_summary(leaves: dict) -> dict:
    """Per array: its sum and L2 norm in float64, what the tolerance check compares."""
    return {k: [float(np.sum(v, dtype=np.float64)),
                float(np.sqrt(np.sum(np.square(v, dtype=np.float64))))]
            for k, v in leaves.items() if np.issubdtype(v.dtype, np.floating)}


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
    from gnc_brax.records import runlog
    metrics = [{k: v for k, v in m.items() if k not in CLOCK} for m in runlog.read_metrics(out)]
    leaves = params_leaves(out / runlog.PARAMS, online=not name.startswith("offline:"))
    result = {"metrics": metrics, "params_sha256": params_checksum(leaves),
              "params_summary": params_summary(leaves)}
    return json.loads(json.dumps(result))  # the same float round trip as the files


# --- which machine made a record ------------------------------------------------------------

def cpu_of(cpuinfo: str) -> dict:
    """The facts of /proc/cpuinfo's first processor that decide XLA's CPU code: vendor, family
    and model (LLVM picks its target CPU from them) and the vector instruction sets."""
    fields = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            break
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    isa = sorted(f for f in fields.get("flags", "").split()
                 if f.startswith(("avx", "fma", "sse4", "amx", "f16c")))
    return {"vendor": fields.get("vendor_id", "?"), "family": fields.get("cpu family", "?"),
            "model": fields.get("model", "?"), "isa": isa}


def machine_key(cpuinfo: str = None, versions: dict = None, xla_flags: str = None) -> dict:
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = f"vendor_id : {platform.processor() or platform.machine()}\n"
    if versions is None:
        from importlib.metadata import PackageNotFoundError, version
        versions = {}
        for name in NUMERIC_PACKAGES:
            try:
                versions[name] = version(name)
            except PackageNotFoundError:
                versions[name] = None
    xla_flags = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    return {"arch": platform.machine(), "cpu": cpu_of(cpuinfo), "versions": versions,
            "xla_flags": " ".join(sorted(xla_flags.split()))}


def record_name(key: dict) -> str:
    cpu = key["cpu"]
    widest = "avx512" if any(f.startswith("avx512") for f in cpu["isa"]) else (
        "avx2" if "avx2" in cpu["isa"] else "novec")
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    return f"{cpu['vendor']}-{cpu['family']}-{cpu['model']}-{widest}-{digest}.json"


def pick_exact(folder: Path, key: dict):
    """The exact record made on a machine with this key, or None: the whole key must match."""
    path = folder / record_name(key)
    if not path.exists():
        return None
    record = json.loads(path.read_text())
    return record if record["machine"] == key else None


# --- the checks -----------------------------------------------------------------------------

def close(want, got) -> bool:
    if isinstance(want, float) or isinstance(got, float):
        if not isinstance(got, (int, float)) or not isinstance(want, (int, float)):
            return False
        if want != want or got != got:
            return want != want and got != got  # NaN only where NaN was recorded
        return abs(want - got) <= ATOL + RTOL * max(abs(want), abs(got))
    return want == got


def differences(want: dict, got: dict, exact: bool) -> list:
    """What differs between two results of one run, as readable lines."""
    same = (lambda w, g: w == g or (w != w and g != g)) if exact else close
    found = []
    if len(want["metrics"]) != len(got["metrics"]):
        found.append(f"{len(got['metrics'])} epochs, {len(want['metrics'])} recorded")
    for epoch, (w, g) in enumerate(zip(want["metrics"], got["metrics"]), 1):
        # Every recorded metric; metrics added since may be new.
        changed = {k: (w[k], g.get(k)) for k in w if not same(w[k], g.get(k))}
        if changed:
            found.append(f"epoch {epoch}: (recorded, now) {changed}")
    if exact:
        if want["params_sha256"] != got["params_sha256"]:
            found.append("final parameters differ")
    else:
        changed = {k: (v, got["params_summary"].get(k)) for k, v in want["params_summary"].items()
                   if not (got["params_summary"].get(k) is not None
                           and all(map(close, v, got["params_summary"][k])))}
        if changed or set(got["params_summary"]) != set(want["params_summary"]):
            found.append(f"final parameters' (sum, norm) differ: {changed}")
    return found


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Each run once per worker, for both checks."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = run(name, tmp_path_factory.mktemp(name.replace(":", "_")))
        return cache[name]
    return get


@pytest.mark.parametrize("name", list(RUNS))
def test_tiny_run_matches_the_reference(name, results):
    found = differences(json.loads(REFERENCE.read_text())["runs"][name], results(name),
                        exact=False)
    assert not found, f"{name}: " + "; ".join(found)


@pytest.mark.parametrize("name", list(RUNS))
def test_tiny_run_is_bit_exact_on_this_machine(name, results):
    record = pick_exact(EXACT, machine_key())
    if record is None:
        pytest.skip(f"no exact record for this machine ({record_name(machine_key())}); "
                    "make one with: python tests/test_golden.py --record")
    if name not in record["runs"]:  # dropped from it when a change moved this run's numbers
        pytest.skip(f"{record_name(machine_key())} has no record of {name} since its numbers "
                    "were changed on purpose; make one with: python tests/test_golden.py --record")
    found = differences(record["runs"][name], results(name), exact=True)
    assert not found, f"{name}: " + "; ".join(found)


INTEL = ("vendor_id : GenuineIntel\ncpu family : 6\nmodel : 143\n"
         "flags : fpu sse4_1 sse4_2 avx avx2 fma f16c avx512f avx512bw avx512vl amx_tile\n\n"
         "vendor_id : GenuineIntel\n")
AMD = ("vendor_id : AuthenticAMD\ncpu family : 25\nmodel : 1\n"
       "flags : fpu sse4_1 sse4_2 avx avx2 fma f16c\n\n")


def test_the_record_for_this_machine_is_picked(tmp_path):
    versions = {name: "1.0" for name in NUMERIC_PACKAGES}
    keys = {cpu: machine_key(text, versions, FAST_COMPILE) for cpu, text in
            [("intel", INTEL), ("amd", AMD)]}
    assert "avx512f" in keys["intel"]["cpu"]["isa"] and keys["intel"]["cpu"]["model"] == "143"
    assert "avx512f" not in keys["amd"]["cpu"]["isa"] and keys["amd"]["cpu"]["family"] == "25"
    for cpu, key in keys.items():
        (tmp_path / record_name(key)).write_text(json.dumps({"machine": key, "runs": cpu}))
    assert record_name(keys["intel"]).startswith("GenuineIntel-6-143-avx512-")
    assert {cpu: pick_exact(tmp_path, key)["runs"] for cpu, key in keys.items()} == {
        "intel": "intel", "amd": "amd"}
    # Another version of a numeric package, or the other XLA flag set: no record applies.
    assert pick_exact(tmp_path, machine_key(AMD, dict(versions, jaxlib="1.1"), FAST_COMPILE)) \
        is None
    assert pick_exact(tmp_path, machine_key(AMD, versions, "")) is None
    # A record whose content is another machine's, under this machine's name, is not taken.
    (tmp_path / record_name(keys["amd"])).write_text(json.dumps(
        {"machine": keys["intel"], "runs": "intel"}))
    assert pick_exact(tmp_path, keys["amd"]) is None
    # This machine's own key is read from the host and the installed packages.
    key = machine_key()
    assert key["cpu"]["vendor"] != "?" and key["versions"]["jax"] == __import__("jax").__version__
    assert key == machine_key()


def test_the_tolerance_sees_a_planted_difference(results):
    """The check compares every metric and parameter: a relative change of 1e-3 in one metric
    or one array's norm is caught, one of 1e-6 (rounding) is not."""
    got = results("gnc")
    assert not differences(got, got, exact=False)
    for scale, caught in [(1 + 1e-3, True), (1 + 1e-6, False)]:
        changed = json.loads(json.dumps(got))
        changed["metrics"][-1]["critic_loss"] *= scale
        assert bool(differences(got, changed, exact=False)) == caught
        changed = json.loads(json.dumps(got))
        first = sorted(changed["params_summary"])[0]
        changed["params_summary"][first][1] *= scale
        assert bool(differences(got, changed, exact=False)) == caught


def record(reference: bool) -> None:
    """Runs every tiny run under both of the suite's XLA flag sets (a child process each: XLA
    reads its flags once) and writes this machine's exact records, and the reference too."""
    base = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f != FAST_COMPILE)
    for flags in (base, f"{base} {FAST_COMPILE}".strip()):
        env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", GNC_BRAX_COMPILE_CACHE="")
        argv = [sys.executable, __file__, "--record-one"] + (
            ["--reference"] if reference and FAST_COMPILE in flags else [])
        subprocess.run(argv, env=env, check=True)


def record_one(reference: bool) -> None:
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        runs = {name: run(name, Path(tmp)) for name in RUNS}
    key = machine_key()
    EXACT.mkdir(parents=True, exist_ok=True)
    (EXACT / record_name(key)).write_text(
        json.dumps({"machine": key, "runs": runs}, indent=1, sort_keys=True) + "\n")
    print(f"recorded {len(runs)} runs in {EXACT / record_name(key)}")
    if reference:
        REFERENCE.write_text(json.dumps({"machine": key, "runs": runs}, indent=1,
                                        sort_keys=True) + "\n")
        print(f"and in {REFERENCE}")


if __name__ == "__main__" and sys.argv[1:2] in (["--record"], ["--record-one"]):
    sys.path.insert(0, str(ROOT))
    (record if sys.argv[1] == "--record" else record_one)("--reference" in sys.argv[2:])
