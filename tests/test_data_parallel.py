"""Data parallel over 4 (forced) CPU devices: same results as one device, learns, replicas agree."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import train

ROOT = Path(__file__).resolve().parent.parent


def test_four_devices_match_one_and_learn():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "data_parallel_probe.py")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4 and result["env_devices"] == 4
    assert result["param_shards_equal"]
    # The same global settings (16 envs, batch 128): over these 48 updates the two agree to
    # float rounding (sums over the split batch are reordered).
    for a, b in zip(result["one"], result["four"]):
        for key in ("eval_return", "critic_loss", "actor_loss", "q_mean"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-5)
    assert result["learn_final"] > 50, result["learn_final"]  # random: about 21


def test_device_flags_are_checked(capsys):
    assert train.main(["--env", "point_mass", "--devices", "3"]) == 2
    assert "not divisible by --devices 3" in capsys.readouterr().err
    assert train.main(["--env", "point_mass", "--devices", "8", "--num_envs", "16",
                       "--compile_cache", "", "--out", "/tmp/gnc_brax_never"]) == 2
    assert "only 1 local device here" in capsys.readouterr().err
    assert train.main(["--env", "point_mass", "--devices", "all", "--seeds", "2"]) == 2
    assert "--devices is for single runs" in capsys.readouterr().err
