"""TensorBoard and W&B hold what metrics.jsonl holds: read back with their own readers (not
ours), for a run, a resume after a crash, and W&B's offline files. Other tests reuse
``assert_events_match_metrics`` (a SIGTERM'd run and its resume, a sweep, an offline run)."""
import json
import math
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

import train
from gnc_brax.records import checkpoint, runlog

BLOCK = 32768  # W&B's .wandb files are LevelDB-style logs of 32 KiB blocks


def tensorboard_scalars(folder: Path) -> dict:
    """tag -> [(step, value)], as TensorBoard's own reader loads the folder."""
    from tensorboard.backend.event_processing import event_accumulator as ea
    acc = ea.EventAccumulator(str(folder), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def assert_events_match_metrics(folder: Path, step_field: str = "env_steps") -> None:
    """Every number of every record at its step, once; nothing else."""
    folder = Path(folder)
    assert len(list(folder.glob("events.out.tfevents.*"))) == 1, list(folder.iterdir())
    records = runlog.read_metrics(folder)
    assert records
    shown = tensorboard_scalars(folder)
    expected = {}
    for record in records:
        for key, value in record.items():
            if key != step_field and (value is None or isinstance(value, (int, float))):
                expected.setdefault(key, []).append(
                    (record[step_field], math.nan if value is None else float(value)))
    assert set(shown) == set(expected), set(shown) ^ set(expected)
    for tag, points in expected.items():
        got = shown[tag]
        assert [s for s, _ in got] == [s for s, _ in points], tag
        np.testing.assert_array_equal(np.float32([v for _, v in got]),
                                      np.float32([v for _, v in points]), err_msg=tag)


def wandb_history(folder: Path) -> dict:
    """W&B run id -> {_step: logged values}, from every offline W&B run file under the folder
    (a resumed W&B run has one per session), read as the block log it is (W&B's own protobuf
    records); a step that one W&B run logged twice is an error."""
    from wandb.proto import wandb_internal_pb2
    out = {}
    for path in sorted(Path(folder).glob("wandb/offline-run-*/run-*.wandb")):
        data = path.read_bytes()
        assert data[:4] == b":W&B"
        pos, pending = 7, b""
        while pos + 7 <= len(data):
            left = BLOCK - pos % BLOCK
            _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
            if left < 7 or (kind == 0 and length == 0):
                pos += left
                continue
            chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
            if kind in (2, 3):  # the first and middle parts of a long record
                pending += chunk
                continue
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending + chunk)
            pending = b""
            if record.WhichOneof("record_type") == "run":
                rows = out.setdefault(record.run.run_id, {})
            if record.WhichOneof("record_type") == "history":
                row = {i.key or "/".join(i.nested_key): json.loads(i.value_json)
                       for i in record.history.item}
                assert row["_step"] not in rows, f"step {row['_step']} logged twice"
                rows[row["_step"]] = row
    return out


def assert_wandb_matches_metrics(folder: Path, run_id: str) -> None:
    rows = wandb_history(folder)[run_id]
    records = runlog.read_metrics(folder)
    assert sorted(rows) == [r["env_steps"] for r in records]
    for record in records:
        row = rows[record["env_steps"]]
        for key, value in record.items():
            if key != "env_steps" and isinstance(value, (int, float)):
                assert row[key] == pytest.approx(value, rel=1e-12), key


@pytest.fixture
def no_wandb_account(monkeypatch, tmp_path):
    """No W&B login anywhere: offline mode, nothing sent."""
    for name in ("WANDB_MODE", "WANDB_API_KEY", "WANDB_BASE_URL"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb-config"))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "wandb-cache"))


def test_wandb_offline_and_tensorboard_hold_the_records_through_a_stop_and_a_crash(
        tmp_path, no_wandb_account, capsys):
    pytest.importorskip("wandb", reason="wandb is not installed (the wandb extra)")
    from gnc_brax.records.resumed import resumed
    from gnc_brax.run.runner import Interrupted, train_run
    from gnc_brax.config import TrainConfig, default_hyper
    from gnc_brax.logs.weights_biases import mode
    from tests.test_checkpoint import TINY
    assert mode() == "offline"
    out = tmp_path / "run"
    # Stopped after epoch 2 (what a SIGTERM does: the checkpoint of epoch 2 is written), resumed.
    config = TrainConfig(**TINY, episode_length=15)  # test_checkpoint's run: cached programs
    with pytest.raises(Interrupted):
        train_run(config, default_hyper("gnc"), out, stop_after_epochs=2,
                  checkpoints=checkpoint.Schedule(every=1), loggers=("tensorboard", "wandb"),
                  print_fn=print)
    assert "(upload with: wandb sync" in capsys.readouterr().out
    r = resumed(out)
    train_run(r.config, r.hyper, out, resume=r.info, checkpoints=r.checkpoints, print_fn=print)
    assert_events_match_metrics(out)
    first = json.loads((out / "wandb_run.json").read_text())["id"]
    assert set(wandb_history(out)) == {first}  # the resume continued the same W&B run
    assert_wandb_matches_metrics(out, first)
    kept_by_first = wandb_history(out)[first]
    # A crash after epoch 4 was logged but before its checkpoint: the resume re-runs epoch 4.
    shutil.rmtree(out / "checkpoints" / "4")
    (out / "status.json").write_text('{"finished": false}')
    before = tensorboard_scalars(out)["eval_return"]
    r = resumed(out)
    train_run(r.config, r.hyper, out, resume=r.info, checkpoints=r.checkpoints, print_fn=print)
    assert "holds this run's history" in capsys.readouterr().out
    assert_events_match_metrics(out)  # epoch 4 once, as run again (the same numbers on CPU)
    assert tensorboard_scalars(out)["eval_return"] == before
    # A new W&B run with the whole history: the old one had logged epoch 4 of another.
    second = json.loads((out / "wandb_run.json").read_text())["id"]
    assert set(wandb_history(out)) == {first, second} and second != first
    assert_wandb_matches_metrics(out, second)
    assert wandb_history(out)[first] == kept_by_first  # left as it was


def test_wandb_without_the_package_is_one_line_and_exit_2(monkeypatch, capsys):
    import builtins
    real = builtins.__import__

    def no_wandb(name, *args, **kwargs):
        if name == "wandb" or name.startswith("wandb."):
            raise ImportError("No module named 'wandb'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_wandb)
    assert train.main(["--env", "point_mass", "--logger", "wandb"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[wandb]"' in err, err


def test_a_run_without_loggers_writes_no_event_file(tmp_path):
    from gnc_brax.logs import RunLogs
    logs = RunLogs((), tmp_path, {}, "env_steps")
    logs.write({"epoch": 1, "env_steps": 10})
    logs.close()
    assert list(tmp_path.iterdir()) == []


def test_tensorboard_serves_the_curves_of_a_run_folder(tmp_path):
    """``tensorboard --logdir RUN_DIR``, as the README says: its HTTP API returns the records."""
    import socket
    import subprocess
    import sys
    import time
    import urllib.request
    from gnc_brax.logs import RunLogs
    records = [{"epoch": e, "env_steps": 1000 * e, "eval_return": 10.0 * e, "wall_s": 2.0 * e}
               for e in (1, 2, 3)]
    info = {"config": {"algo": "gnc", "env": "point_mass", "seed": 0}, "hyper": {"beta": 0.1}}
    run_logs = RunLogs(("tensorboard",), tmp_path, info, "env_steps")
    for record in records:
        run_logs.write(record)
    run_logs.close()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen(
        [sys.executable, "-m", "tensorboard.main", "--logdir", str(tmp_path), "--host",
         "127.0.0.1", "--port", str(port), "--reload_interval", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}/data/plugin/scalars/scalars?run=.&tag=eval_return"
    try:
        deadline, points = time.time() + 90, None
        while time.time() < deadline and not points:
            try:
                points = json.loads(urllib.request.urlopen(url, timeout=5).read())
            except (OSError, ValueError):
                time.sleep(1)
        assert points, server.stderr.read() if server.poll() is not None else "no answer"
        # [wall time, step, value] per point; the wall times are the run's own clock.
        assert [(p[1], p[2]) for p in points] == [(1000, 10.0), (2000, 20.0), (3000, 30.0)]
        assert points[1][0] - points[0][0] == pytest.approx(2.0, abs=0.01)
    finally:
        server.terminate()
        server.wait(timeout=30)
