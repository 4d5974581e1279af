"""Data parallel over 4 (forced) CPU devices: same results as one device, learns, and every
device's trained copy of the parameters, gathered from it, agrees."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import train

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_four_devices_match_one_and_learn():
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")  # the suite's own
               + " --xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "data_parallel_probe.py")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4 and result["env_devices"] == 4
    # Each device's own trained copy, gathered from it after training: all the same.
    assert result["device_copies"] == 4 and result["params_equal_across_devices"]
    assert result["gather_sees_planted_drift"]  # the check can fail
    # Each device's replay ring stays on it (no buffer-sized collective: a flat ring with a
    # dynamic write position made XLA all-gather the whole buffer), and the gradients are
    # all-reduced (true data parallelism, not every device computing the whole batch).
    assert result["replay_sized_collectives"] == 0
    assert result["gradient_all_reduce"]
    # The same global settings (16 envs, batch 128, 4 replay rings): over these 48 updates the
    # two agree to float rounding (sums over the split batch are reordered).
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


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_are_one_run(tmp_path):
    """jax.distributed on localhost: 2 CPU processes of one device each train the tiny env,
    write one run folder, resume it from their joint checkpoint, and run a 2-seed sweep."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "multiprocess_probe.py"),
                               str(i), port, str(tmp_path)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    try:
        outs = [p.communicate(timeout=900) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    zero, one = (json.loads(out.strip().splitlines()[-1]) for out, _ in outs)
    assert (zero["process"], one["process"]) == (0, 1)
    assert zero["processes"] == 2 and zero["devices"] == 2
    assert zero["first_exit_code"] == one["first_exit_code"] == 0
    # Each process steps its own half of the envs...
    assert zero["env_rows"] == 8 and zero["env_rows_here"] == one["env_rows_here"] == 4
    # ...and they agree on every parameter, bit for bit, and on every metric.
    for key in ("policy", "critic", "sweep_policy"):
        assert zero[key] == one[key], key
    assert zero["metrics"] == one["metrics"]
    assert [m["epoch"] for m in zero["metrics"]] == [1, 2, 3]  # resumed for a third epoch
    assert zero["metrics"][-1]["grad_steps"] > zero["metrics"][0]["grad_steps"] > 0
    # The sweep's two seeds are two different runs.
    assert zero["sweep_seeds"][0] != zero["sweep_seeds"][1]
    # Only process 0 speaks, and the folders it wrote are whole.
    assert zero["printed_lines"] > 0 and one["printed_lines"] == 0
    assert json.loads((tmp_path / "run" / "status.json").read_text())["finished"]
    assert len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()) == 3
    assert (tmp_path / "run" / "params.msgpack").stat().st_size > 0
    summary = (tmp_path / "sweep" / "summary.csv").read_text().splitlines()
    assert len(summary) == 2 and summary[1].split(",")[0] == "2"  # header + 1 row of 2 seeds


def test_launch_flags_are_checked(capsys):
    assert train.main(["--env", "point_mass", "--num_processes", "2"]) == 2
    assert "--coordinator, --process_id missing" in capsys.readouterr().err
    assert train.main(["--env", "point_mass", "--coordinator", "localhost:1",
                       "--num_processes", "2", "--process_id", "2"]) == 2
    assert "--process_id must be in [0, 2), got 2" in capsys.readouterr().err
    assert train.main(["--env", "point_mass", "--coordinator", "nowhere",
                       "--num_processes", "2", "--process_id", "0"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    assert train.main(["--env", "point_mass", "--coordinator", "localhost:1",
                       "--num_processes", "0", "--process_id", "0"]) == 2
    assert "--num_processes must be a positive integer" in capsys.readouterr().err
