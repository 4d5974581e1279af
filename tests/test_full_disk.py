"""The disk fills at each write of a run and of a sweep (issue 29's fault injection): the
command ends in one line (exit 2), nothing written before is lost, and the folder either
resumes or, where nothing could be kept, is replaced by ``--overwrite``, to the uninterrupted
result bit for bit. Every write goes through ``runlog.atomic_write``, ``runlog.append_metrics``,
the loggers' ``RunLogs.write`` or ``checkpoint.Writer._write``: the disk is "full" at the N-th
of them. (A dataset's write: test_bad_input.py::test_two_makes_into_one_folder_and_a_full_disk.)
"""
import contextlib
import errno
import os

import pytest

import train
from gnc_brax.records import checkpoint, runlog

pytestmark = pytest.mark.slow
TINY = ["--env", "point_mass", "--num_envs", "4", "--num_timesteps", str(32 + 3 * 4 * 8),
        "--num_evals", "3", "--batch_size", "16", "--hidden_size", "16", "--learning_starts",
        "32", "--num_eval_envs", "2", "--episode_length", "10", "--buffer_size", "200",
        "--checkpoint_every", "1", "--compile_cache", ""]
SWEEP = TINY + ["--sweep", "beta=0,0.1"]


@contextlib.contextmanager
def disk_full_at(n, seen):
    """The ``n``-th write (1-based) raises ENOSPC, as a full disk does; ``seen`` gets every
    write's kind. n=None: count only."""
    from gnc_brax import logs
    saved = {}

    def wrap(owner, name, kind):
        real = getattr(owner, name)
        saved[(owner, name)] = real

        def write(*args, **kwargs):
            seen.append(kind)
            if n is not None and len(seen) == n:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real(*args, **kwargs)
        setattr(owner, name, write)
    wrap(runlog, "atomic_write", "file")
    wrap(runlog, "append_metrics", "metrics")
    wrap(logs.RunLogs, "write", "logger")
    wrap(checkpoint.Writer, "_write", "checkpoint")
    try:
        yield
    finally:
        for (owner, name), real in saved.items():
            setattr(owner, name, real)


def finished_files(folder):
    """What a finished folder holds that must not depend on how it got there."""
    out = {}
    for path in sorted(folder.rglob("params.msgpack")):
        out[str(path.relative_to(folder))] = path.read_bytes()
    for path in sorted(folder.rglob("metrics.jsonl")):
        out[str(path.relative_to(folder))] = [
            {k: v for k, v in m.items() if not (k.endswith("_s") or k.endswith("sps"))}  # clocks
            for m in runlog.read_metrics(path.parent)]
    return out


@pytest.mark.parametrize("argv", [TINY, SWEEP], ids=["run", "sweep"])
def test_a_full_disk_at_any_write_loses_nothing_and_the_run_recovers(tmp_path, capsys, argv):
    whole = tmp_path / "whole"
    writes = []
    with disk_full_at(None, writes):
        assert train.main(argv + ["--out", str(whole)]) == 0
    want = finished_files(whole)
    # Each kind of write, at its first, a middle and its last occurrence.
    points = sorted({i + 1 for kind in set(writes) for i in
                     [k for k, w in enumerate(writes) if w == kind][::3][:2] +
                     [max(k for k, w in enumerate(writes) if w == kind)]})
    assert len(points) >= 6, writes
    for n in points:
        out = tmp_path / f"full_at_{n}"
        capsys.readouterr()
        with disk_full_at(n, []):
            code = train.main(argv + ["--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and "No space left on device" in err, \
            (n, writes[n - 1], code, err)
        kept = {k: v for k, v in finished_files(out).items() if k.endswith("metrics.jsonl")}
        if checkpoint.latest(out) is not None:
            assert train.main(["--resume", str(out), "--compile_cache", ""]) == 0, \
                (n, capsys.readouterr().err)
        else:
            assert train.main(argv + ["--out", str(out), "--overwrite"]) == 0, \
                (n, capsys.readouterr().err)
        got = finished_files(out)
        assert got == want, (n, writes[n - 1])
        for name, records in kept.items():  # what was written before the disk filled stays
            assert got[name][:len(records)] == records, (n, name)
