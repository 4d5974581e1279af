import os
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# XLA's CPU fusion emitters off: the tiny env's programs compile in about 60% of the time (the
# suite is mostly compiling), and every test that compares runs compares them under the same
# flags. The numbers differ from XLA's defaults in the last bits, so the golden records exist
# for both (tests/test_golden.py); GNC_BRAX_XLA_DEFAULTS=1 runs the suite as users' runs
# compile (CI does, for the golden runs). Checked once: XLA aborts on a flag it doesn't know.
FAST_COMPILE = "--xla_cpu_use_fusion_emitters=false"
if os.environ.get("GNC_BRAX_XLA_DEFAULTS") != "1" and FAST_COMPILE not in os.environ.get(
        "XLA_FLAGS", ""):
    import subprocess
    flags = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"],
                           env=dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu"),
                           capture_output=True)
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = flags

# One XLA compilation cache for the whole test session, shared by the xdist workers and the
# subprocesses they start (they inherit the environment; JAX reads it at import): most of the
# suite's time is compiling the tiny env's programs, and many tests compile the same ones (a
# run, its resume, the uninterrupted run it is compared with). A cached program is the same
# executable, so results are unchanged. The process that made the folder (the controller)
# removes it at the end. GNC_BRAX_TEST_CACHE=0 compiles everything afresh.
OWNS_CACHE = "GNC_BRAX_TEST_XLA_CACHE" not in os.environ
if OWNS_CACHE:
    os.environ["GNC_BRAX_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="gnc_brax_test_xla_")
if os.environ.get("GNC_BRAX_TEST_CACHE", "1") != "0":
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["GNC_BRAX_TEST_XLA_CACHE"])
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# train.py's own default cache is the same folder (never the user's ~/.cache): where a test
# passes --compile_cache '' the environment's cache above still serves it.
os.environ.setdefault("GNC_BRAX_COMPILE_CACHE", os.environ["GNC_BRAX_TEST_XLA_CACHE"]
                      if os.environ.get("GNC_BRAX_TEST_CACHE", "1") != "0" else "")


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _jax_cache_config_restored():
    """An in-process ``train.main`` sets jax's cache folder for the whole worker
    (``compile_cache.use_compile_cache``): the next test must not inherit it (a relative one, drawn by
    test_entry_points, put this machine's compile times in the repository's ``x.png/``)."""
    import jax
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    kept = {name: getattr(jax.config, name) for name in names}
    yield
    for name, value in kept.items():
        if getattr(jax.config, name) != value:
            jax.config.update(name, value)


def pytest_sessionfinish(session, exitstatus):
    if OWNS_CACHE:
        shutil.rmtree(os.environ["GNC_BRAX_TEST_XLA_CACHE"], ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``slow`` (multi-device and multi-process runs, a SAC training) run only
    with GNC_BRAX_SLOW=1: ``GNC_BRAX_SLOW=1 python -m pytest -m slow``, which CI runs after the
    default suite."""
    if os.environ.get("GNC_BRAX_SLOW"):
        return
    skip = pytest.mark.skip(reason="slow (multi-device, multi-process or long); set "
                                   "GNC_BRAX_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
