"""Run folders written before the issue-13 redesign (commit 30b51e8: a gnc and a td3 tiny run,
in tests/golden/old_runs) still ``--eval`` to the return of their own last evaluation, and a
``--resume`` of their checkpoints, whose state has another structure now, is refused in one
line (exit 2), never half-restored."""
import re
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OLD = Path(__file__).parent / "golden" / "old_runs"
sys.path.insert(0, str(ROOT))
import train  # noqa: E402
from gnc_brax.records import runlog  # noqa: E402


@pytest.mark.parametrize("algo", ["gnc", "td3"])
def test_an_old_run_folder_still_evaluates(algo, tmp_path, capsys):
    run = tmp_path / algo
    shutil.copytree(OLD / algo, run)
    assert train.main(["--eval", str(run), "--compile_cache", ""]) == 0
    out = capsys.readouterr().out
    mean = float(re.search(r"return: mean (\S+)", out).group(1))
    assert mean == pytest.approx(runlog.read_metrics(run)[-1]["eval_return"], abs=1e-3), out


def test_an_old_checkpoint_is_not_resumed(tmp_path, capsys):
    run = tmp_path / "gnc"
    shutil.copytree(OLD / "gnc", run)
    before = sorted(p.name for p in run.rglob("*"))
    assert train.main(["--resume", str(run), "--num_timesteps", "200",
                       "--compile_cache", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checkpoint" in err, err
    assert sorted(p.name for p in run.rglob("*")) == before  # nothing written
