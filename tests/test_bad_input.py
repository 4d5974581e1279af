"""Issue 29's cases of bad input and damaged folders: each one line and exit 2 (or a refusal)
before anything long starts, where before the fix it was a traceback, a wrong finish or a
silent success. The cases that need a trained run are in test_run_safety.py and test_sweep.py;
README "Runs that lose nothing" lists which test holds each promise."""
import errno
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import train
from gnc_brax.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--env", "point_mass", "--num_envs", "4", "--num_timesteps", "400", "--num_evals",
        "1", "--batch_size", "16", "--hidden_size", "16", "--learning_starts", "16",
        "--num_eval_envs", "2", "--compile_cache", ""]


def one_line(capsys, code, says):
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and says in err, (code, err)
    return err


@pytest.mark.parametrize("extra, says", [
    (["--devices", "0"], "a device count is positive, or all"),
    (["--runs_per_batch", "3"], "--runs_per_batch splits a sweep's runs"),
    (["--logger", "tensorboard,,wandb"], "--logger 'tensorboard,,wandb'"),
    (["--logger", "tensorboard,tensorboard"], "--logger"),
    (["--out", ""], "--out '': give a folder"),
    (["--out", "  "], "--out '': give a folder"),
    (["--beta", "1e-50"], "--beta 1e-50 is 0 in float32"),
])
def test_flags_that_would_change_nothing_or_mean_another_thing_are_refused(
        tmp_path, capsys, extra, says):
    one_line(capsys, train.main(TINY + extra + ["--out", str(tmp_path / "run")]
                                if "--out" not in extra else TINY + extra), says)
    assert not (tmp_path / "run").exists()


def test_a_compile_cache_that_is_a_file_is_refused(tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.write_text("not a folder")
    argv = [a if a != "" else str(cache) for a in TINY] + ["--out", str(tmp_path / "run")]
    one_line(capsys, train.main(argv), "--compile_cache")
    assert cache.read_text() == "not a folder" and not (tmp_path / "run").exists()


@pytest.mark.parametrize("env, says", [
    ({"WANDB_MODE": "bogus"}, "WANDB_MODE='bogus' is not a W&B mode"),
    ({"WANDB_MODE": "online", "WANDB_BASE_URL": "http://127.0.0.1:9"},
     "is online but 127.0.0.1:9 can't be reached"),
])
def test_weights_and_biases_is_checked_before_anything_compiles(tmp_path, capsys, monkeypatch,
                                                                 env, says):
    pytest.importorskip("wandb", reason="the wandb extra")
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    one_line(capsys, train.main(TINY + ["--logger", "wandb", "--out", str(tmp_path / "r")]),
             says)
    assert not (tmp_path / "r").exists()


def test_a_run_that_applied_almost_no_update_is_not_a_success():
    from gnc_brax.run.driver import too_many_skipped
    # The audit's case: --max_skipped 1, 3583 of 3584 updates skipped.
    assert too_many_skipped({}, {"nonfinite_updates": 3583, "grad_steps": 3584}, 1.0,
                            "grad_steps")
    assert "it applied fewer than 1%" in too_many_skipped(
        {"nonfinite_updates": 99, "grad_steps": 100},
        {"nonfinite_updates": 199, "grad_steps": 200}, 1.0, "grad_steps")
    # An epoch that skipped all its updates, in a run that applied half of them: the limit's
    # call (test_checkpoint.py's injected NaN rewards go on under skip).
    assert too_many_skipped({"nonfinite_updates": 0, "grad_steps": 100},
                            {"nonfinite_updates": 100, "grad_steps": 200}, 1.0,
                            "grad_steps") is None
    # Under the limit and learning: fine.
    assert too_many_skipped({}, {"nonfinite_updates": 5, "grad_steps": 100}, 0.1,
                            "grad_steps") is None


def test_offline_references_that_make_the_score_meaningless_are_refused():
    from gnc_brax.offline.cli import references
    data = SimpleNamespace(metadata={"ref_random_return": 10.0, "ref_expert_return": 90.0})
    args = lambda **kw: SimpleNamespace(**{"random_return": None, "expert_return": None, **kw})
    assert references(args(), data) == (10.0, 90.0)
    with pytest.raises(ConfigError, match="--expert_return must be a finite number"):
        references(args(expert_return=float("nan")), data)
    with pytest.raises(ConfigError, match="equals the random return"):
        references(args(expert_return=10.0), data)


def offline_folder(tmp_path: Path) -> Path:
    run = tmp_path / "offline"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({
        "config": {"algo": "gnc-bc", "env": "point_mass"}, "hyper": {}, "offline": True}))
    return run


@pytest.mark.parametrize("argv, says", [
    (lambda t: ["--eval", str(offline_folder(t))], "is an offline run (gnc-bc)"),
    (lambda t: ["--eval", str(t), "--seed", "-1"], "--seed must be in 0..2^32-1"),
])
def test_eval_of_what_it_cannot_evaluate_is_one_line(tmp_path, capsys, argv, says):
    one_line(capsys, train.main(argv(tmp_path)), says)


def test_an_evaluation_too_big_for_memory_is_refused_before_it_compiles(monkeypatch):
    from gnc_brax.inspection import episodes
    from gnc_brax.inspection.run import InspectError
    from gnc_brax.loop import make_train
    from gnc_brax.config import TrainConfig
    trainer = make_train(TrainConfig(env="point_mass", num_envs=4, num_eval_envs=2))
    with pytest.raises(InspectError, match="--episodes 100000000 needs about"):
        episodes.check_eval_memory(trainer, 100_000_000)
    episodes.check_eval_memory(trainer, 1000)  # fits


def make(tmp_path, *extra):
    from gnc_brax.offline.make_cli import make_main
    return make_main(["--env", "point_mass", "--kind", "random", "--size", "200",
                      "--out", str(tmp_path / "data"), "--compile_cache", "", *extra],
                     print_fn=lambda _: None)


def test_datasets_make_refuses_a_bad_out_or_size_in_one_line(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("mine")
    from gnc_brax.offline.make_cli import make_main
    with pytest.raises(ConfigError, match="a file, not a folder"):
        make_main(["--env", "point_mass", "--kind", "random", "--out", str(tmp_path / "file")])
    assert (tmp_path / "file").read_text() == "mine"
    with pytest.raises(ConfigError, match=r"--size 1000000000000000 needs about"):
        make_main(["--env", "point_mass", "--kind", "random", "--size", "1e15",
                   "--out", str(tmp_path / "d")])
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p).endswith("ro") else
                        real_access(p, m))
    with pytest.raises(ConfigError, match="can't write datasets there"):
        make_main(["--env", "point_mass", "--kind", "random", "--out", str(tmp_path / "ro")])


def test_two_makes_into_one_folder_and_a_full_disk(tmp_path, monkeypatch):
    import fcntl
    from gnc_brax.records import manifest
    (tmp_path / "data").mkdir()
    manifest.start(tmp_path / "data")  # as the other make did before it took its lock
    manifest.enter(tmp_path / "data", ".point_mass.make.lock")
    fd = os.open(tmp_path / "data" / ".point_mass.make.lock", os.O_RDWR | os.O_CREAT)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR); "
        "fcntl.flock(fd, fcntl.LOCK_EX); print('held', flush=True); time.sleep(120)"),
        str(tmp_path / "data" / ".point_mass.make.lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match="another make is writing point_mass's"):
            make(tmp_path)
    finally:
        holder.kill()
        holder.wait()
        os.close(fd)
    # The disk fills while the file is written: one line, no half file left behind.
    import h5py

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(h5py.Group, "create_dataset", full)
    with pytest.raises(ConfigError, match=r"writing .*point_mass-random.hdf5 failed \(No space"):
        make(tmp_path)
    # Nor a lock: it goes with the make that took it.
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == [manifest.NAME]


def test_plot_and_compare_to_an_unwritable_place_are_one_line(tmp_path, capsys, monkeypatch):
    from gnc_brax import compare, plot
    (tmp_path / "afile").write_text("mine")
    code = compare.main(["--envs", "point_mass", "--algos", "gnc", "--seeds", "2",
                         "--out", str(tmp_path / "afile")], print_fn=lambda _: None)
    one_line(capsys, code, "is a file, not a folder")
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p).endswith("ro") else
                        real_access(p, m))
    code = compare.main(["--envs", "point_mass", "--algos", "gnc", "--seeds", "2",
                         "--out", str(tmp_path / "ro")], print_fn=lambda _: None)
    one_line(capsys, code, "can't write there")
    import matplotlib.figure

    def read_only(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", read_only)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"algo": "gnc", "env": "point_mass",
                                                            "seed": 0}, "hyper": {}}))
    (run / "metrics.jsonl").write_text(json.dumps({"epoch": 1, "env_steps": 10,
                                                   "eval_return": 1.0}) + "\n")
    code = plot.main([str(run), "--out", str(tmp_path / "c.png")])
    one_line(capsys, code, "can't write it (Permission denied)")
