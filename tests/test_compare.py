"""The comparison command on the tiny env: table and plots hold the runs' numbers; it resumes."""
import csv

import numpy as np
import pytest

from gnc_brax import compare, runlog


def test_compare_two_algos_two_seeds_and_resume(tmp_path):
    out = tmp_path / "results"
    # Small networks and batches: the table and plots are under test, not the learning.
    argv = ["--envs", "point_mass", "--algos", "sac,td3", "--seeds", "2", "--num_timesteps",
            "416", "--out", str(out), "--flags",
            "--num_evals 2 --num_envs 4 --batch_size 16 --grad_updates_per_step 2 "
            "--learning_starts 16 --hidden_size 16 --critic_layers 1 --policy_layers 1 "
            "--num_eval_envs 2 --episode_length 10 --buffer_size 64 --compile_cache ''"]
    lines = []
    assert compare.main(argv, print_fn=lines.append) == 0
    with open(out / "table.csv") as f:
        rows = {r["algo"]: r for r in csv.DictReader(f)}
    for algo in ("sac", "td3"):
        finals = [runlog.read_metrics(d)[-1]["eval_return"]
                  for d in sorted((out / "cells" / "point_mass" / algo / "runs").iterdir())]
        assert len(finals) == 2
        np.testing.assert_allclose(float(rows[algo]["mean"]), np.mean(finals), rtol=1e-6)
    table = (out / "table.md").read_text()
    best = max(("sac", "td3"), key=lambda a: float(rows[a]["mean"]))
    assert f"| {best} | **" in table
    assert (out / "curves_point_mass.png").stat().st_size > 5000
    # Again with the same folder: both cells are kept, nothing reruns.
    before = (out / "cells" / "point_mass" / "sac" / "runs" / "seed=0" / "metrics.jsonl").read_text()
    lines = []
    assert compare.main(argv, print_fn=lines.append) == 0
    assert sum("finished earlier, kept" in line for line in lines) == 2
    after = (out / "cells" / "point_mass" / "sac" / "runs" / "seed=0" / "metrics.jsonl").read_text()
    assert before == after


@pytest.mark.parametrize("argv, message", [
    (["--envs", "nope"], "unknown env"),
    (["--envs", "point_mass", "--algos", "ppo"], "unknown algo"),
    (["--envs", "point_mass", "--seeds", "0"], "--seeds must be a positive integer"),
    (["--envs", "point_mass", "--flags", "--beta nan"], "finite"),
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
    table = compare.write_tables(tmp_path, ["point_mass"], ["sac", "td3"], cells)
    with open(tmp_path / "table.csv") as f:
        rows = {r["algo"]: r for r in csv.DictReader(f)}
    assert int(rows["td3"]["seeds"]) == 2 and int(rows["td3"]["diverged"]) == 1
    np.testing.assert_allclose(float(rows["td3"]["mean"]), (85.0 + 9.0) / 2)
    assert int(rows["sac"]["diverged"]) == 0
    assert "(1/2 diverged)" in table and "| sac | **85.0" in table
    assert cells["point_mass", "td3"]["curves"][1] == [9.0, 9.0]  # held at its score
