"""train.py: every bad input is one line on stderr and exit code 2; a smoke run writes its folder."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import train
from envs import REGISTRY
from gnc_brax import runlog

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("argv, message", [
    (["--env", "nope"], "unknown env 'nope'; available: ant"),
    (["--algo", "ppo"], "invalid choice: 'ppo'"),
    (["--num_envs", "0"], "--num_envs must be a positive integer"),
    (["--batch_size", "-3"], "--batch_size must be a positive integer"),
    (["--num_envs", "ten"], "not an integer"),
    (["--beta", "nan"], "--beta must be a finite number"),
    (["--beta", "-0.1"], "--beta must be >= 0"),
    (["--alpha", "-1"], "--alpha must be >= 0"),
    (["--alpha", "inf"], "--alpha must be a finite number"),
    (["--gamma", "1.5"], "--gamma must be in [0, 1)"),
    (["--tau", "0"], "--tau must be in (0, 1]"),
    (["--lr_actor", "0"], "--lr_actor must be > 0"),
    (["--env", "point_mass", "--num_timesteps", "100"], "is too small"),
    (["--env", "point_mass", "--buffer_size", "8"], "smaller than --num_envs"),
    (["--buffer_size", "1e12"], "lower --buffer_size"),
    (["--learn_alpha", "true", "--alpha", "0"], "--learn_alpha needs an initial --alpha > 0"),
    (["--bogus_flag", "1"], "unrecognized arguments"),
    (["--checkpoint_every", "2", "--checkpoint_interval", "60"], "give one"),
    (["--checkpoint_interval", "-1"], "--checkpoint_interval must be a number of seconds"),
    (["--checkpoint_interval", "nan"], "--checkpoint_interval must be a number of seconds"),
    (["--resume", "runs/x", "--checkpoint_every", "3"], "--checkpoint_every would change it"),
    (["--resume", "runs/x", "--keep_checkpoints", "3"], "--keep_checkpoints would change it"),
    (["--resume", "runs/x", "--overwrite"], "--overwrite would change it"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("train.py: error: "), err
    assert message in err, err


def test_out_holding_a_finished_run_is_refused(tmp_path, capsys):
    runlog.write_json(tmp_path / runlog.STATUS, {"finished": True})
    assert train.main(["--env", "point_mass", "--out", str(tmp_path)]) == 2
    assert "already holds a finished run" in capsys.readouterr().err
    assert json.loads((tmp_path / runlog.STATUS).read_text()) == {"finished": True}


def test_list_envs(capsys):
    assert train.main(["--list_envs"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = [line.split()[0] for line in out[1:]]
    assert names == list(REGISTRY)
    hopper = next(line for line in out if line.startswith("hopper")).split()
    assert hopper[1:4] == ["11", "3", "1000"]


def test_help_documents_every_flag():
    out = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    for flag in ("--env", "--algo", "--num_envs", "--num_timesteps", "--beta", "--alpha",
                 "--seed", "--batch_size", "--grad_updates_per_step", "--num_evals",
                 "--num_eval_envs", "--out", "--pr_gradient", "--policy"):
        assert flag in out


def test_smoke_run_through_a_subprocess(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "train.py", "--env", "point_mass", "--num_timesteps", "3000",
         "--num_evals", "3", "--out", str(out), "--compile_cache", ""],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "eval" in proc.stdout and "done: eval return" in proc.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["env"] == "point_mass" and config["config"]["algo"] == "gnc"
    assert config["resolved"]["updates_per_transition"] == pytest.approx(8 / 16)
    assert config["versions"]["jax"] and config["device"]["platform"] == "cpu"
    lines = runlog.read_metrics(out)
    assert [m["epoch"] for m in lines] == [1, 2, 3]
    for key in ("env_steps", "wall_s", "eval_return", "eval_return_std", "sps", "critic_loss",
                "actor_loss", "q_mean", "grad_a_q_norm"):
        assert all(m[key] is not None for m in lines), key
    assert lines[-1]["env_steps"] <= 3000
    assert (out / "params.msgpack").stat().st_size > 0
    status = json.loads((out / "status.json").read_text())
    assert status["finished"] and status["final_eval_return"] == lines[-1]["eval_return"]
