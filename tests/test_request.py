"""Issue 53 part 1: gnc_brax.train and gnc_brax.sweep build a typed request from their keywords'
values (``gnc_brax/request.py``), checked by each flag's kind, never a command line to parse."""
import argparse

import pytest

import gnc_brax
from gnc_brax import cli
from gnc_brax.config import ConfigError
from gnc_brax.request import from_keywords


@pytest.mark.parametrize("values, says", [
    (dict(normalize_observations="false"), "^normalize_observations must be True or False, "
                                           "got 'false'$"),
    (dict(num_envs="8"), "^num_envs must be an integer, got '8'$"),
    (dict(num_envs=8.5), "^num_envs must be an integer, got 8.5$"),
    (dict(batch_size=True), "^batch_size must be an integer, got True$"),
    (dict(beta="0.1"), "^beta must be a number or 'auto', got '0.1'$"),
    (dict(tau=None, learning_rate=[1e-3]), r"^learning_rate must be a number or 'auto', got \[0.001\]$"),
    (dict(policy="tanhh"), r"^policy: invalid choice: 'tanhh' \(choose from "),
    (dict(devices=0), "^devices: a device count is positive, or 'all': got 0$"),
    (dict(no_such=1), "^unknown keyword no_such$"),
])
def test_a_keyword_is_checked_by_the_kind_of_its_flag(values, says):
    """Text the CLI would have parsed ("false", "8") is not a Python value of that kind: it was
    accepted as one when the keywords became flags; a bool is not an integer."""
    with pytest.raises(ConfigError, match=says):
        from_keywords("point_mass", values)


def test_a_request_is_the_cli_parse_of_the_same_flags():
    """The reference is train.py's own parse of the flags written out by hand."""
    request = from_keywords("point_mass", dict(
        algo="sac", seeds=2, learning_rate=1e-3, discounting=0.9, normalize_observations=False,
        num_envs=8.0, num_timesteps=1e6, devices=1, checkpoint_every=2, logger="none",
        runs_per_batch=4), swept={"alpha": [0.1, 0.2]}, pbt=3)
    args, config, hyper, axes = cli.parse([
        "--env", "point_mass", "--algo", "sac", "--seeds", "2", "--lr_actor", "0.001",
        "--lr_critic", "0.001", "--gamma", "0.9", "--normalize_obs", "false", "--num_envs", "8",
        "--num_timesteps", "1000000", "--devices", "1", "--checkpoint_every", "2",
        "--logger", "none", "--runs_per_batch", "4", "--sweep", "alpha=0.1,0.2", "--pbt",
        "--pbt_every", "3"])
    assert request.config == config and request.hyper == hyper and request.axes == axes
    assert (request.seeds, request.runs_per_batch, request.pbt_every) == (
        args.seeds, args.runs_per_batch, args.pbt_every) == (2, 4, 3)
    assert request.checkpoints == cli.checkpoint_schedule(args)
    assert request.loggers == tuple(args.logger) == ()


def test_brax_spellings_on_the_command_line_are_ours():
    """Issue 54: train.py refused --max_replay_size and --discounting, which the API takes."""
    ours = cli.parse(["--env", "point_mass", "--gamma", "0.9", "--buffer_size", "4000",
                      "--learning_starts", "64", "--normalize_obs", "false",
                      "--reward_scale", "2", "--lr_actor", "0.001", "--lr_critic", "0.001"])
    brax = cli.parse(["--env", "point_mass", "--discounting", "0.9", "--max_replay_size", "4000",
                      "--min_replay_size", "64", "--normalize_observations", "false",
                      "--reward_scaling", "2", "--learning_rate", "0.001"])
    assert ours[1:] == brax[1:]
    for argv in (["--learning_rate", "1e-3", "--lr_actor", "1e-4"],
                 ["--lr_critic", "1e-4", "--learning_rate", "1e-3"]):
        with pytest.raises((ConfigError, SystemExit)):
            cli.parse(["--env", "point_mass"] + argv)


def test_no_api_path_parses_a_command_line(monkeypatch):
    """Every parse the API makes is of no flags at all (the defaults it then sets by value)."""
    from gnc_brax import sweeps
    from gnc_brax.run import runner
    seen = []
    real = argparse.ArgumentParser.parse_args

    def recorded(self, args=None, namespace=None):
        seen.append(list(args) if args is not None else None)
        return real(self, args, namespace)

    class Started(Exception):
        pass

    def started(*args, **kwargs):
        raise Started
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", recorded)
    monkeypatch.setattr(runner, "train_run", started)
    monkeypatch.setattr(sweeps, "run_sweep", started)
    with pytest.raises(Started):
        gnc_brax.train("point_mass", num_envs=4, beta=0.1, learning_rate=1e-3, print_fn=None)
    with pytest.raises(Started):
        gnc_brax.sweep("point_mass", beta=[0.0, 0.1], seeds=2, num_envs=4, pbt=True,
                       print_fn=None)
    assert seen and all(a == [] for a in seen), seen


def test_a_folder_that_is_not_a_path_is_refused_in_words(monkeypatch):
    """``train(out=5)`` raised a bare TypeError from pathlib, after the run's set-up."""
    from gnc_brax.run import runner

    def started(*args, **kwargs):
        raise AssertionError("a run started: the input was not refused before it")
    monkeypatch.setattr(runner, "train_run", started)
    with pytest.raises(ConfigError, match=r"^out must be a folder's path \(a str or Path\), got 5$"):
        gnc_brax.train("point_mass", out=5, print_fn=None)
    with pytest.raises(ConfigError, match=r"^resume must be a folder's path .*, got \[\]$"):
        gnc_brax.sweep("point_mass", resume=[], print_fn=None)
