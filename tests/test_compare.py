"""The comparison command on the tiny env: table and plots hold the runs' numbers; it resumes."""
import csv
import shutil

import numpy as np
import pytest

from gnc_brax import compare, verdict
from gnc_brax.records import runlog


TINY = ("--num_evals 2 --num_envs 4 --batch_size 16 --grad_updates_per_step 2 "
        "--learning_starts 16 --hidden_size 16 --critic_layers 1 --policy_layers 1 "
        "--num_eval_envs 2 --episode_length 10 --buffer_size 64 --compile_cache ''")


def test_compare_with_a_beta_sweep_and_resume(tmp_path, capsys):
    """gnc's cell runs β = 0 and 0.05 in one program, td3's its defaults: three rows, each
    row's numbers its runs' own, the claim decided from them; a second call keeps the cells."""
    out = tmp_path / "results"
    # Small networks and batches: the table and plots are under test, not the learning.
    argv = ["--envs", "point_mass", "--algos", "gnc,td3", "--sweep", "beta=0,0.05", "--seeds",
            "2", "--num_timesteps", "416", "--out", str(out), "--flags", TINY]
    lines = []
    assert compare.main(argv, print_fn=lines.append) in (0, 3)
    with open(out / "table.csv") as f:
        rows = {r["row"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"gnc beta=0", "gnc beta=0.05", "td3"}
    runs = out / "cells" / "point_mass"
    members = {"gnc beta=0": sorted((runs / "gnc" / "runs").glob("beta=0_seed=*")),
               "gnc beta=0.05": sorted((runs / "gnc" / "runs").glob("beta=0.05_seed=*")),
               "td3": sorted(p for p in (runs / "td3" / "runs").iterdir() if p.is_dir())}
    finals = {}
    for row, dirs in members.items():
        finals[row] = [runlog.read_metrics(d)[-1]["eval_return"] for d in dirs]
        assert len(finals[row]) == 2 and int(rows[row]["seeds"]) == 2
        np.testing.assert_allclose(float(rows[row]["mean"]), np.mean(finals[row]), rtol=1e-6)
        np.testing.assert_allclose(float(rows[row]["std"]), np.std(finals[row], ddof=1),
                                   rtol=1e-6)
        assert float(rows[row]["min"]) == min(finals[row])
    # The claim, from the runs' own numbers (its tests are tests/test_verdict.py's).
    mean = {r: np.mean(v) for r, v in finals.items()}
    table = (out / "table.md").read_text()
    pairs = {r: verdict.compare_pair(finals["gnc beta=0.05"], finals[r])
             for r in ("gnc beta=0", "td3")}
    assert f"claim **{verdict.judge(pairs)}" in table, table
    for r, p in pairs.items():
        assert f"| {r} | {p['diff']:+.1f} | {p['p_return']:.3f} |" in table
    for row, dirs in members.items():  # each seed's best evaluation, averaged
        bests = [max(m["eval_return"] for m in runlog.read_metrics(d)) for d in dirs]
        np.testing.assert_allclose(float(rows[row]["best"]), np.mean(bests), rtol=1e-6)
    best = max(mean, key=mean.get)
    assert f"| **{best}** |" in table
    assert (out / "curves_point_mass.png").stat().st_size > 5000
    # Again with the same folder: both cells are kept, nothing reruns.
    before = (members["td3"][0] / "metrics.jsonl").read_text()
    lines = []
    assert compare.main(argv, print_fn=lines.append) in (0, 3)
    assert sum("finished earlier, kept" in line for line in lines) == 2
    assert (members["td3"][0] / "metrics.jsonl").read_text() == before
    # Other settings for this folder would mix two experiments: refused, nothing run.
    lines = []
    assert compare.main(replaced_flag(argv, "--seeds", "3"), print_fn=lines.append) == 2
    assert not lines
    # A finished cell copied without its runs/ (as a GPU call's working tree got it): one line.
    capsys.readouterr()
    shutil.rmtree(runs / "td3" / "runs")
    assert compare.main(argv, print_fn=lines.append) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no runs/ folder" in err, err


def replaced_flag(argv, flag, value):
    argv = list(argv)
    argv[argv.index(flag) + 1] = value
    return argv


def test_a_cell_cut_short_continues_from_its_checkpoint(tmp_path):
    """A cell stopped after its first epoch (as a GPU call's time limit stops it) is resumed
    by the next call, not rerun: it ends with both epochs and the first one kept."""
    from gnc_brax.cli import parse
    from gnc_brax.sweeps import run_sweep
    out = tmp_path / "results"
    argv = ["--envs", "point_mass", "--algos", "sac", "--seeds", "2", "--num_timesteps", "416",
            "--out", str(out), "--flags", TINY]
    cell = out / "cells" / "point_mass" / "sac"
    args = compare.parse_args(argv)
    parsed, config, hyper, axes = parse(compare.cell_argv("point_mass", "sac", args))
    from gnc_brax.records import manifest
    from gnc_brax.run.driver import Interrupted
    out.mkdir()
    manifest.start(out)  # the folders as compare.main makes them
    manifest.subfolder(manifest.subfolder(out, "cells"), "point_mass")
    with pytest.raises(Interrupted):  # as a SIGTERM after epoch 1 stops it
        run_sweep(config, hyper, axes or [], parsed.seeds, cell, stop_after_epochs=1,
                  print_fn=lambda *_: None)
    first = (cell / "runs" / "seed=0" / "metrics.jsonl").read_text()
    assert len(first.splitlines()) == 1 and not runlog.is_finished(cell)
    lines = []
    assert compare.main(argv, print_fn=lines.append) == 0
    assert any("resuming from its checkpoint" in line for line in lines), lines
    metrics = (cell / "runs" / "seed=0" / "metrics.jsonl").read_text()
    assert metrics.startswith(first) and len(metrics.splitlines()) == 2


@pytest.mark.parametrize("argv, message", [
    (["--envs", "nope"], "unknown env"),
    (["--envs", ""], "--envs '' names none"),  # a traceback once (an empty table's CSV)
    (["--envs", "point_mass", "--algos", ","], "--algos ',' names none"),
    (["--envs", "point_mass", "--algos", "ppo"], "unknown algo"),
    (["--envs", "point_mass", "--seeds", "0"], "--seeds must be a positive integer"),
    (["--envs", "point_mass", "--flags", "--beta nan"], "finite"),
    (["--envs", "point_mass", "--algos", "td3", "--sweep", "beta=0,0.1"], "no algo of td3"),
    (["--envs", "point_mass", "--algos", "gnc", "--sweep", "beta=0,nan"], "finite"),
])
def test_bad_input(argv, message, capsys, tmp_path):
    assert compare.main(argv + ["--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_the_table_counts_diverged_seeds_and_scores_them(tmp_path):
    """Folders as a comparison leaves them (no training): a diverged seed's metrics stop at
    its divergence; it stays in the mean with its last finite evaluation, and is counted."""
    finals = {"sac": {"seed=0": ([10.0, 80.0], "finished"), "seed=1": ([12.0, 90.0], "finished")},
              "td3": {"seed=0": ([11.0, 85.0], "finished"), "seed=1": ([9.0], "diverged")}}
    for algo, runs in finals.items():
        for name, (returns, status) in runs.items():
            d = tmp_path / "cells" / "point_mass" / algo / "runs" / name
            d.mkdir(parents=True)
            for i, r in enumerate(returns):
                runlog.append_metrics(d, {"epoch": i + 1, "env_steps": 100 * (i + 1),
                                          "eval_return": r})
            runlog.write_json(d / runlog.STATUS, {"status": status})
    cells = compare.collect(tmp_path, ["point_mass"], ["sac", "td3"])
    table = compare.write_tables(tmp_path, cells)
    with open(tmp_path / "table.csv") as f:
        rows = {r["algo"]: r for r in csv.DictReader(f)}
    assert int(rows["td3"]["seeds"]) == 2 and int(rows["td3"]["diverged"]) == 1
    np.testing.assert_allclose(float(rows["td3"]["mean"]), (85.0 + 9.0) / 2)
    assert float(rows["td3"]["min"]) == 9.0
    assert int(rows["sac"]["diverged"]) == 0
    assert "| td3 | 2 | 1 | 47.0 |" in table and "| **sac** | 2 | 0 | 85.0 |" in table
    assert "claim not checked" in table  # no gnc row
    assert cells["point_mass"]["td3"]["curves"][1] == [9.0, 9.0]  # held at its score


def test_a_signal_that_stops_a_cell_is_one_line(tmp_path, monkeypatch, capsys):
    """A SIGTERM stops a cell at its epoch's end with a checkpoint (the cell's Interrupted):
    the comparison says so in one line, with the signal's exit code, not a traceback."""
    from gnc_brax.run.driver import Interrupted

    def stopped(*args, **kwargs):
        raise Interrupted("stopped by signal 15 after epoch 2; checkpoint in ...", 143)
    monkeypatch.setattr(compare, "run_cell", stopped)
    argv = ["--envs", "point_mass", "--algos", "sac", "--seeds", "2", "--num_timesteps", "416",
            "--out", str(tmp_path / "results"), "--flags", TINY]
    assert compare.main(argv, print_fn=lambda *_: None) == 143
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "stopped by signal 15" in err and "same command" in err


def test_a_non_finite_evaluation_mid_run_is_a_gap_not_a_crash(tmp_path):
    """An evaluation whose episodes blew up (metrics.jsonl holds null, as an MJX pendulum's did
    at 82K steps while its parameters stayed finite): the sweep's summary and the comparison
    plot it as a gap, keep the seed, and score it by its last evaluation."""
    from gnc_brax import stats, summary
    from gnc_brax.records.members import RunSpec
    returns = {"seed=0": [10.0, None, 30.0], "seed=1": [12.0, 20.0, 28.0]}
    for name, ys in returns.items():
        d = tmp_path / "cells" / "point_mass" / "sac" / "runs" / name
        d.mkdir(parents=True)
        for i, r in enumerate(ys):
            runlog.append_metrics(d, {"epoch": i + 1, "env_steps": 100 * (i + 1),
                                      "eval_return": r})
        runlog.write_json(d / runlog.STATUS, {"status": "finished"})
    cells = compare.collect(tmp_path, ["point_mass"], ["sac"])
    curves = cells["point_mass"]["sac"]["curves"]
    assert np.isnan(curves[0][1]) and curves[1] == [12.0, 20.0, 28.0]
    assert cells["point_mass"]["sac"]["final"] == [30.0, 28.0]
    table = compare.write_tables(tmp_path, cells)
    assert "| 29.0 |" in table.replace("**sac**", "sac")  # mean of the two final scores
    drawn = stats.plot_curves(tmp_path / "curves.png", {"sac": {
        "x": [100, 200, 300], "runs": curves}}, "gap")
    assert drawn["lines"] == 3 and (tmp_path / "curves.png").stat().st_size > 5000
    root = tmp_path / "cells" / "point_mass" / "sac"
    runs = [RunSpec(name=n, seed=i, hyper={}, swept={}) for i, n in enumerate(returns)]
    rows = summary.summarize(root, runs, [], "sac on point_mass", print_fn=lambda *_: None)
    assert rows[0]["mean"] == pytest.approx(29.0) and (root / "curves.png").exists()
