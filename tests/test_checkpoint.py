"""Runs that lose nothing: resume equals an uninterrupted run, kills keep the last checkpoint,
non-finite values stop or are skipped, and bad folders are refused without change."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

import train
from envs.tiny import PointMass
from gnc_brax.records import checkpoint, runlog
from gnc_brax.config import ConfigError, TrainConfig, default_hyper
from gnc_brax.records.resumed import resumed
from gnc_brax.run.runner import Interrupted, NonFiniteError, resume_config, train_run
from tests.test_golden import LONG_ONLINE
from tests.test_loggers import assert_events_match_metrics

# Its module fixtures (runs, compiled trainers) are made once per xdist worker: keep it on one.
pytestmark = pytest.mark.xdist_group("test_checkpoint")

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(env="point_mass", algo="gnc", num_envs=16, batch_size=64, grad_updates_per_step=4,
            hidden_size=32, num_eval_envs=8, buffer_size=4000, learning_starts=160,
            normalize_obs=True, num_timesteps=160 + 4 * 16 * 10, num_evals=4)
HYPER = default_hyper(TINY["algo"])
QUIET = dict(print_fn=lambda _: None)
EVERY = dict(checkpoints=checkpoint.Schedule(every=1))  # a checkpoint after every epoch
TIMING = {"wall_s", "epoch_s", "sps", "compute_sps", "checkpoint_s", "compile_s"}


def _folder_digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        if p.is_file() and p.name != ".lock":  # the run folder's lock file holds no data
            h.update(str(p.relative_to(path)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("ckpt")
    # 15-step episodes: the envs restart from start states redrawn every epoch (a resume must
    # draw the same ones).
    config = TrainConfig(**TINY, episode_length=15)
    train_run(config, HYPER, base / "whole", **EVERY, **QUIET)
    with pytest.raises(Interrupted):
        train_run(config, HYPER, base / "split", stop_after_epochs=2, **EVERY, **QUIET)
    r = resumed(base / "split")
    resumed_config, hyper, checkpoints = r.config, r.hyper, r.checkpoints
    assert checkpoints == EVERY["checkpoints"]  # the run's own schedule comes back
    train_run(resumed_config, hyper, base / "split", resume=r.info, checkpoints=checkpoints,
              **QUIET)
    return base


def test_resume_equals_the_uninterrupted_run(runs):
    whole, split = runs / "whole", runs / "split"
    assert (whole / "params.msgpack").read_bytes() == (split / "params.msgpack").read_bytes()
    a, b = runlog.read_metrics(whole), runlog.read_metrics(split)
    assert [m["epoch"] for m in b] == [1, 2, 3, 4]  # no gap, no duplicate
    for x, y in zip(a, b):
        assert {k: v for k, v in x.items() if k not in TIMING} == \
               {k: v for k, v in y.items() if k not in TIMING}
    assert runlog.is_finished(split)
    assert sorted(p.name for p in (split / "checkpoints").iterdir() if p.is_dir()) == ["3", "4"]
    for run in (whole, split):
        assert_events_match_metrics(run)


def test_an_interrupted_write_leaves_the_previous_checkpoint(runs, tmp_path):
    import shutil
    run = tmp_path / "run"
    shutil.copytree(runs / "whole", run)
    # What a SIGKILL in the middle of orbax's write of epoch 4 leaves: the run unfinished, a
    # temporary, unfinished step folder beside epoch 3's.
    shutil.rmtree(run / "checkpoints" / "4")
    (run / "status.json").write_text('{"finished": false}')
    partial = run / "checkpoints" / "4.orbax-checkpoint-tmp-1234567"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "half_written").write_bytes(b"\0" * 100)
    assert checkpoint.latest(run) == 3
    config, hyper, _ = resume_config(run)
    from gnc_brax.loop import make_train
    import jax
    from gnc_brax.config import make_hyper
    trainer = make_train(config)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), make_hyper(config.algo, hyper))
    from gnc_brax.run.runner import run_identity
    state, progress, epoch = checkpoint.restore(run, template, run_identity(config, hyper))
    assert epoch == 3 and int(state.epochs) == 3 and progress["epoch"] == 3
    assert int(state.replay.size) > 0  # the replay buffer came back too


def test_bad_resumes_are_one_line_exit_2_and_change_nothing(runs, tmp_path, capsys):
    import shutil
    cases = {}
    corrupt = tmp_path / "corrupt"
    shutil.copytree(runs / "whole", corrupt)
    (corrupt / "status.json").write_text('{"finished": false}')  # as if stopped at epoch 4
    for f in (corrupt / "checkpoints" / "4").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    cases[corrupt] = "can't be read"
    foreign = tmp_path / "foreign"
    shutil.copytree(runs / "whole", foreign)
    (foreign / "status.json").write_text('{"finished": false}')
    info = json.loads((foreign / "config.json").read_text())
    info["config"]["hidden_size"] = 48
    (foreign / "config.json").write_text(json.dumps(info))
    # The stored shapes are not its own: refused before the restore is tried.
    cases[foreign] = "belongs to another run than this config describes (config.hidden_size: 32 in the checkpoint, 48 in this run)"
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "config.json").write_text('{"hello": 1}')
    cases[stranger] = "not a run folder"
    for folder, message in cases.items():
        before = _folder_digest(folder)
        assert train.main(["--resume", str(folder), "--compile_cache", ""]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
        assert _folder_digest(folder) == before
    assert train.main(["--resume", str(tmp_path / "missing")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert train.main(["--resume", str(runs / "whole"), "--beta", "0.2"]) == 2
    assert "--beta would change it" in capsys.readouterr().err


def test_the_schedule_writes_by_wall_clock_or_every_n_and_always_at_the_end():
    by_time = checkpoint.Schedule(interval_s=600)
    assert not by_time.due(1, 599.0, final=False) and by_time.due(1, 600.0, final=False)
    assert by_time.due(1, 0.0, final=True)
    every_3 = checkpoint.Schedule(every=3)
    assert [every_3.due(i, 1e9, final=False) for i in range(1, 7)] == [False, False, True] * 2
    assert every_3.due(4, 0.0, final=True)


def test_a_signal_during_a_background_write_resumes_bit_exact(runs, tmp_path, monkeypatch):
    """SIGTERM lands while epoch 2's checkpoint is still being written in the background: the
    run finishes epoch 3, writes it, waits for the writes and stops; resuming it ends with the
    uninterrupted run's parameters, bit for bit."""
    real_save, in_flight = checkpoint.Writer.save, []

    def save_then_signal(self, epoch, state, progress):
        held = real_save(self, epoch, state, progress)
        if epoch == 2:
            in_flight.append(self.in_flight())
            os.kill(os.getpid(), signal.SIGTERM)
        return held

    monkeypatch.setattr(checkpoint.Writer, "save", save_then_signal)
    run = tmp_path / "run"
    with pytest.raises(Interrupted) as stopped:
        train_run(TrainConfig(**TINY, episode_length=15), HYPER, run, **EVERY, **QUIET)
    monkeypatch.undo()
    assert in_flight == [True] and stopped.value.code == 128 + signal.SIGTERM
    assert checkpoint.latest(run) == 3 and [m["epoch"] for m in runlog.read_metrics(run)] == [1, 2, 3]
    r = resumed(run)
    train_run(r.config, r.hyper, run, resume=r.info, checkpoints=r.checkpoints, **QUIET)
    assert (run / "params.msgpack").read_bytes() == (runs / "whole" / "params.msgpack").read_bytes()
    metrics = runlog.read_metrics(run)
    assert all(m["sps"] <= m["compute_sps"] for m in metrics)  # wall clock holds the compute


def test_raising_the_budget_adds_epochs(runs):
    config, _, _ = resume_config(runs / "whole", TINY["num_timesteps"] + 2 * 16 * 10)
    assert config.num_evals == 6 and config.steps_per_epoch == 10
    with pytest.raises(ConfigError, match="may only be raised"):
        resume_config(runs / "whole", 200)


def test_sigterm_writes_a_checkpoint_and_resume_continues(tmp_path):
    out = tmp_path / "run"
    # The golden gnc run's programs (the session's cache serves them) over 400 short epochs:
    # the signal lands within the run's first few.
    cmd = [sys.executable, "train.py", *LONG_ONLINE, "--algo", "gnc", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 300
    while time.time() < deadline and len(runlog.read_metrics(out)) < 1:
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "checkpoint in" in err and "--resume" in err
    stopped_at = checkpoint.latest(out)
    assert stopped_at is not None and stopped_at < 400
    # The default schedule writes by wall clock (every 10 minutes) and on a stop: here, once.
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if p.is_dir()) == [
        str(stopped_at)]
    assert [m["epoch"] for m in runlog.read_metrics(out)] == list(range(1, stopped_at + 1))
    assert_events_match_metrics(out)
    done = subprocess.run([sys.executable, "train.py", "--resume", str(out), "--compile_cache",
                           ""], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert [m["epoch"] for m in runlog.read_metrics(out)] == list(range(1, 401))
    assert runlog.is_finished(out)
    assert_events_match_metrics(out)


@pytest.mark.parametrize("mode", ["stop", "skip"])
def test_an_injected_nan_reward_stops_or_is_skipped(mode, tmp_path):
    # Skip may skip every update of an epoch here (--max_skipped 1): what it counts is checked.
    config = TrainConfig(**{**TINY, "on_nonfinite": mode, "normalize_obs": False,
                            **({"max_skipped": 1.0} if mode == "skip" else {})})
    env = PointMass(nan_reward_at=30)  # every episode's rewards turn NaN from step 30 on
    if mode == "stop":
        with pytest.raises(NonFiniteError) as err:
            train_run(config, HYPER, tmp_path / "run", env=env, **EVERY, **QUIET)
        message = str(err.value)
        assert "non-finite critic loss" in message and "at env step" in message
        # The NaN rewards start at episode step 30, in epoch 2: epoch 1's checkpoint is good.
        assert "(epoch 2)" in message and "last good checkpoint is" in message
        assert message.endswith("a new run with --on_nonfinite skip would skip such updates")
        assert checkpoint.latest(tmp_path / "run") == 1
        assert not runlog.is_finished(tmp_path / "run")
    else:
        result = train_run(config, HYPER, tmp_path / "run", env=env, **QUIET)
        metrics = runlog.read_metrics(tmp_path / "run")
        assert metrics[-1]["nonfinite_updates"] > 0  # counted in the metrics
        assert runlog.is_finished(tmp_path / "run")
        import jax
        state = result["state"]
        for leaf in jax.tree_util.tree_leaves((state.agent["policy"], state.agent["critic"])):
            assert np.all(np.isfinite(leaf))  # the bad updates were not applied


FLAG_NAMES = ["--env", "--algo", "--num_envs", "--num_timesteps", "--beta", "--alpha", "--seed",
              "--batch_size", "--sweep", "--seeds", "--gamma", "--tau", "--policy",
              "--q_relu", "--resume", "--num_evals", "--buffer_size", "--out", "--lr_actor"]
VALUES = st.one_of(st.sampled_from(["0", "-1", "nan", "inf", "1e9", "abc", "", "point_mass",
                                    "gnc", "beta=0,0.1", "num_envs=2", "true", "maybe",
                                    "/nonexistent", "3.5", "1_000"]),
                   st.text(max_size=8))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(FLAG_NAMES), VALUES), max_size=5))
@example(pairs=[("--resume", "\n")])  # found on CI: the error line held the newline
def test_no_command_line_crashes_with_a_traceback(monkeypatch, capsys, pairs):
    """Whatever the flags, train.py exits 0 or 2 with one line; training itself is stubbed."""
    import gnc_brax.run.runner as runner_mod
    import gnc_brax.sweeps as sweep_mod
    monkeypatch.setattr(runner_mod, "train_run", lambda *a, **k: None)
    monkeypatch.setattr(sweep_mod, "run_sweep", lambda *a, **k: None)
    argv = [x for pair in pairs for x in pair]
    code = train.main(argv)
    err = capsys.readouterr().err
    assert code in (0, 2), (argv, err)
    if code == 2:
        assert err.count("\n") == 1 and err.startswith("train.py") and "error: " in err, (argv, err)
