"""Issue 54: a run folder's files never run code. An env named ``package.module:function`` in a
config.json (or a dataset) is imported and called only when the user names it again (``--env``,
the API's ``environment``): evaluating or resuming a folder received from someone else must not
execute what its files name."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

import gnc_brax
from tests.test_accepted_but_wrong import write_run

ROOT = Path(__file__).resolve().parent.parent
FACTORY = "tests.test_run_folder_code:make_marked"


def make_marked():
    """The code a hostile config.json names: calling it leaves a mark."""
    Path(os.environ["GNC_TEST_MARK"]).write_text("called")
    from tests.test_api import make_drift
    return make_drift()


def run_cli(args, mark: Path):
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True,
                          text=True, env={**os.environ, "GNC_TEST_MARK": str(mark)})


@pytest.mark.parametrize("command", [["--eval", "RUN"], ["--resume", "RUN"],
                                     ["--resume", "RUN", "--num_timesteps", "1000"]])
def test_a_factory_named_by_a_run_folder_alone_is_never_called(tmp_path, command):
    run, mark = write_run(tmp_path / "run", env=FACTORY), tmp_path / "mark"
    done = run_cli([str(run) if a == "RUN" else a for a in command], mark)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert f"--env {FACTORY}" in done.stderr, done.stderr  # the way to name it
    assert not mark.exists()


def test_named_again_it_is_called_and_another_name_is_refused(tmp_path):
    run, mark = write_run(tmp_path / "run", env=FACTORY), tmp_path / "mark"
    done = run_cli(["--eval", str(run), "--env", "tests.test_api:make_drift"], mark)
    assert done.returncode == 2 and "trained " + FACTORY in done.stderr, done.stderr
    done = run_cli(["--resume", str(run), "--env", "hopper"], mark)
    assert done.returncode == 2 and not mark.exists(), done.stderr
    done = run_cli(["--eval", str(run), "--env", FACTORY], mark)  # the folder has no params
    assert mark.read_text() == "called", done.stderr
    mark.unlink()
    done = run_cli(["--resume", str(run), "--env", FACTORY], mark)  # nor a checkpoint
    assert mark.read_text() == "called", done.stderr
    ours = write_run(tmp_path / "ours")  # a registry env's run: --env names only its own
    done = run_cli(["--resume", str(ours), "--env", "hopper"], mark)
    assert done.returncode == 2 and "trained point_mass" in done.stderr, done.stderr


def test_load_policy_calls_it_only_when_named(tmp_path, monkeypatch):
    run, mark = write_run(tmp_path / "run", env=FACTORY), tmp_path / "mark"
    monkeypatch.setenv("GNC_TEST_MARK", str(mark))
    monkeypatch.setattr("envs.registry.NAMED", set())  # what earlier tests here named, unnamed
    with pytest.raises(ValueError, match=f"is code .* --env {FACTORY}"):
        gnc_brax.load_policy(run)
    assert not mark.exists()
    with pytest.raises(ValueError):  # named: imported and called, then no params to load
        gnc_brax.load_policy(run, environment=FACTORY)
    assert mark.read_text() == "called"
