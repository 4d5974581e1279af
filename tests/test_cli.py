"""train.py: every bad input is one line on stderr and exit code 2 (the smoke run through a
subprocess is tests/test_inspect.py's run)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

import train
from envs import REGISTRY
from gnc_brax.records import runlog

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("argv, message", [
    (["--env", "nope"], "unknown env 'nope'; available: ant"),
    (["--resume", "no\nsuch"], "--resume no\\nsuch: no such folder"),  # a newline stays escaped
    (["--env", "bad\tname"], "unknown env 'bad\\tname'"),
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
    (["--resume", "runs/x", "--logger", "wandb"], "--logger would change it"),
    (["--logger", "tensorbored"], "--logger 'tensorbored': give tensorboard, wandb"),
    (["--logger", ","], "--logger ',': give tensorboard, wandb"),
    (["--env", "dmc/CheetahWalk"], "unknown env 'dmc/CheetahWalk'; available: ant"),
    # A flag the chosen algorithm does not read is refused, naming the algorithms that read it.
    (["--algo", "td3", "--alpha", "0.7"],
     "--alpha is not read by td3, so it would change nothing; it is read by gnc, gnc-vp, "
     "gnc-pr, sac"),
    (["--algo", "td3", "--beta", "0.2"],
     "--beta is not read by td3, so it would change nothing; it is read by gnc, gnc-vp, gnc-pr"),
    (["--algo", "gnc", "--expl_noise", "0.5"],
     "--expl_noise is not read by gnc, so it would change nothing; it is read by td3, ddpg"),
    (["--algo", "sac", "--sweep", "beta=0,0.1", "--seeds", "2"],
     "--beta is not read by sac, so it would change nothing; it is read by gnc, gnc-vp, gnc-pr"),
    (["--algo", "sac", "--pr_gradient", "diag"],
     "--pr_gradient is not read by sac, so it would change nothing; it is read by gnc, gnc-pr"),
    (["--algo", "ddpg", "--policy_delay", "3"],
     "--policy_delay is not read by ddpg, so it would change nothing; it is read by td3"),
    (["--algo", "ddpg", "--target_noise", "0.1"],
     "--target_noise is not read by ddpg, so it would change nothing; it is read by td3"),
    (["--algo", "td3", "--learn_alpha", "true"],
     "--learn_alpha is not read by td3, so it would change nothing; it is read by gnc, gnc-vp, "
     "gnc-pr, sac"),
    (["--algo", "gnc", "--tau_actor", "0.5"],
     "--tau_actor is not read by gnc, so it would change nothing; it is read by td3, ddpg"),
    (["--lr_alpha", "0.001"], "--lr_alpha is read only with --learn_alpha"),
    (["--learn_alpha", "false", "--lr_alpha", "0.001"],
     "--lr_alpha is read only with --learn_alpha"),
    (["--algo", "td3", "--tau_actor", "0"], "--tau_actor must be in (0, 1]"),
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
    names = [line.split()[0] for line in out[1:] if not line.startswith("(")]
    assert names == list(REGISTRY)
    assert next(line for line in out if line.startswith("dmc/CheetahRun")).split()[1:4] == \
        ["17", "6", "1000"]
    hopper = next(line for line in out if line.startswith("hopper")).split()
    assert hopper[1:4] == ["11", "3", "1000"]


def test_help_documents_every_flag():
    out = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    for flag in ("--env", "--algo", "--num_envs", "--num_timesteps", "--beta", "--alpha",
                 "--seed", "--batch_size", "--grad_updates_per_step", "--num_evals",
                 "--num_eval_envs", "--out", "--pr_gradient", "--policy", "--learn_alpha",
                 "--lr_alpha", "--tau_actor", "--expl_noise", "--target_noise",
                 "--policy_delay", "--num_critics"):
        assert flag in out
    # Each flag read by some algorithms only says which; ddpg's own default is shown.
    flat = " ".join(out.split())
    assert "(read by td3, ddpg) [default: 0.2]" in flat  # --expl_noise
    assert "(read by td3) [default: 2]" in flat  # --policy_delay
    assert "[default: 2; ddpg: 1]" in flat  # --num_critics


@pytest.mark.parametrize("argv, axes, hyper", [
    (["--algo", "td3", "--expl_noise", "0.3"], None, {"expl_noise": 0.3, "tau_actor": 0.005}),
    (["--algo", "sac", "--learn_alpha", "true", "--lr_alpha", "1e-4"], None, {"lr_alpha": 1e-4}),
    (["--algo", "gnc-pr", "--pr_gradient", "diag", "--sweep", "beta=0,0.1"],
     [("beta", [0.0, 0.1])], {"beta": 0.05}),
])
def test_flags_the_algorithm_reads_are_taken(argv, axes, hyper):
    """The other side of the refusals: a flag the algorithm reads gets through, and the traced
    values hold only what that algorithm reads."""
    from gnc_brax.cli import parse
    from gnc_brax.config import default_hyper
    _, config, values, got_axes = parse(["--env", "point_mass"] + argv)
    assert got_axes == axes
    assert set(values) == set(default_hyper(config.algo))
    assert {k: values[k] for k in hyper} == hyper
    if config.algo == "td3":
        assert "alpha" not in values and "beta" not in values


def test_ddpg_gets_its_single_critic_from_the_command_line():
    from gnc_brax.cli import parse
    assert parse(["--env", "point_mass", "--algo", "ddpg"])[1].num_critics == 1
    assert parse(["--env", "point_mass", "--algo", "td3"])[1].num_critics == 2
    given = parse(["--env", "point_mass", "--algo", "ddpg", "--num_critics", "2"])[1]
    assert given.num_critics == 2


def test_a_sweep_of_lr_alpha_with_learn_alpha():
    """lr_alpha is read with --learn_alpha true, so it can be swept then."""
    from gnc_brax.cli import parse
    _, _, _, axes = parse(["--env", "point_mass", "--algo", "sac", "--learn_alpha", "true",
                           "--sweep", "lr_alpha=1e-4,3e-4"])
    assert axes == [("lr_alpha", [1e-4, 3e-4])]
