"""An offline run stopped by SIGTERM resumes, through ``train.py --resume`` and past a torn
later write, to the result of the uninterrupted run, bit for bit on CPU; a NaN in offline training is counted as a diverged
run (exit 3), not averaged in."""
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import train  # noqa: E402
from gnc_brax.records import runlog  # noqa: E402
from tests.test_loggers import assert_events_match_metrics  # noqa: E402

CLOCK = {"wall_s", "epoch_s", "sps", "compute_sps", "checkpoint_s", "updates_per_s"}
FLAGS = ["--env", "point_mass", "--num_updates", "12", "--eval_every", "4", "--batch_size", "8",
         "--hidden_size", "16", "--num_eval_envs", "2", "--episode_length", "10",
         "--compile_cache", ""]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    import h5py
    path = tmp_path_factory.mktemp("data") / "tiny.hdf5"
    rng = np.random.default_rng(1)
    n = 64
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, 4)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        f["rewards"] = rng.uniform(0, 1, n).astype(np.float32)
        f["next_observations"] = rng.normal(size=(n, 4)).astype(np.float32)
        f["terminals"] = rng.uniform(size=n) < 0.05
        f["timeouts"] = (np.arange(n) % 16) == 15
    return path


def learned(folder: Path):
    metrics = [{k: v for k, v in m.items() if k not in CLOCK} for m in runlog.read_metrics(folder)]
    return metrics, (folder / runlog.PARAMS).read_bytes()


@pytest.mark.parametrize("extra", [[], ["--seeds", "2"]], ids=["single", "two_seeds"])
def test_sigterm_then_resume_equals_uninterrupted(dataset, tmp_path, extra, monkeypatch):
    argv = ["--offline", str(dataset), "--algo", "td3-bc"] + FLAGS + extra
    assert train.main(argv + ["--out", str(tmp_path / "whole")]) == 0

    # A real SIGTERM, delivered when the first epoch's line is printed: the run stops at the
    # epoch's end with a checkpoint (exit 128 + 15), then resumes from it.
    from gnc_brax.run.console import Console
    real_line = Console.__call__

    def line_then_term(console, line):
        real_line(console, line)
        if "[1/3]" in line:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(Console, "__call__", line_then_term)
    assert train.main(argv + ["--out", str(tmp_path / "split")]) == 128 + signal.SIGTERM
    monkeypatch.setattr(Console, "__call__", real_line)
    assert not runlog.is_finished(tmp_path / "split")
    # What a SIGKILL in the middle of the next write would leave: an unfinished step folder.
    partial = tmp_path / "split" / "checkpoints" / "2.orbax-checkpoint-tmp-1234567" / "state"
    partial.mkdir(parents=True)
    (partial / "half_written").write_bytes(b"\0" * 100)
    assert train.main(["--resume", str(tmp_path / "split"), "--compile_cache", ""]) == 0

    runs = ["."] if not extra else ["runs/seed=0", "runs/seed=1"]
    for r in runs:
        whole, split = learned(tmp_path / "whole" / r), learned(tmp_path / "split" / r)
        assert len(whole[0]) == 3 and split[0] == whole[0], r
        assert split[1] == whole[1], f"{r}: final parameters differ"
        assert_events_match_metrics(tmp_path / "split" / r, step_field="updates")


def test_resume_refuses_a_changed_dataset(dataset, tmp_path):
    import shutil
    data = tmp_path / "copy.hdf5"
    shutil.copy(dataset, data)
    argv = ["--offline", str(data), "--algo", "iql"] + FLAGS + ["--out", str(tmp_path / "run")]
    assert train.main(argv) == 0
    import h5py
    with h5py.File(data, "a") as f:  # a dataset of another size under the same name
        for k in list(f):
            values = f[k][:]
            del f[k]
            f[k] = values[:-1]
    assert train.main(["--resume", str(tmp_path / "run")]) == 2


def test_a_nan_is_a_diverged_run(dataset, tmp_path):
    """A learning rate that overflows the critic within the first epoch: the run is recorded as
    diverged with its update and quantity, and train.py exits 3."""
    out = tmp_path / "nan"
    argv = ["--offline", str(dataset), "--algo", "td3-bc", "--lr_critic", "1e30"] + FLAGS
    assert train.main(argv + ["--out", str(out)]) == 3
    status = runlog.read_status(out)
    assert status["status"] == "diverged" and status["update"] >= 0, status
    assert "loss" in status["quantity"] or "parameters" in status["quantity"], status


def test_skipping_every_update_is_a_diverged_run_not_a_success(dataset, tmp_path):
    """Under --on_nonfinite skip an overflowing learning rate skips every update: past
    --max_skipped of an epoch the run is counted as diverged (exit 3), not "finished"."""
    out = tmp_path / "skipall"
    argv = ["--offline", str(dataset), "--algo", "td3-bc", "--lr_critic", "1e30",
            "--on_nonfinite", "skip"] + FLAGS
    assert train.main(argv + ["--out", str(out)]) == 3
    status = runlog.read_status(out)
    assert status["status"] == "diverged" and "updates were skipped" in status["quantity"], status


def test_the_updates_shown_are_the_updates_the_run_makes(dataset, tmp_path, capsys):
    """--num_updates goes down to whole evaluation periods: the header shows the updates the
    run makes and says the budget was rounded; the last record is at that count."""
    out = tmp_path / "rounded"
    flags = [f if f != "12" else "10" for f in FLAGS]  # 10 updates, an evaluation every 4
    assert train.main(["--offline", str(dataset), "--algo", "td3-bc", "--out", str(out)]
                      + flags) == 0
    made = runlog.read_metrics(out)[-1]["updates"]
    assert made == 8
    printed = capsys.readouterr().out
    assert f"{made} updates (--num_updates 10 down to whole evaluation periods)" in printed, \
        printed
