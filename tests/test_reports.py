"""The two readers of many runs: ``gnc_brax.mechanism_report`` (what GNC changed, per task) and
``gnc_brax.cross_task`` (one verdict across tasks, rliable), on folders written here by hand,
against the same numbers computed again with NumPy and SciPy."""
import json

import numpy as np
import pytest
from scipy import stats as sps

from gnc_brax import cross_task, mechanism_report
from gnc_brax.run import runlog


def write_run(folder, env, algo, swept, seed, records, status="finished"):
    folder.mkdir(parents=True)
    runlog.write_json(folder / runlog.CONFIG, {
        "config": {"env": env, "algo": algo, "seed": seed}, "hyper": swept,
        "sweep_run": {"seed": seed, "swept": swept}})
    for i, record in enumerate(records):
        runlog.append_metrics(folder, {"epoch": i + 1, "env_steps": 100 * (i + 1), **record})
    runlog.write_json(folder / runlog.STATUS, {"status": status, "finished": True})


# --- mechanism_report -------------------------------------------------------------------------

def test_mechanism_report_scores_each_seed_by_its_runs_mean(tmp_path):
    """A seed's score is the mean of its evaluations; a row's cell the mean [95% CI] over seeds;
    each GNC row against beta=0 by Welch's t-test; the terms against the Q term."""
    rng = np.random.default_rng(0)
    values = {}
    for beta in (0.0, 0.05):
        for seed in range(3):
            over = rng.normal(-10 if beta else -4, 1.0, size=4)
            term = np.full(4, 0.1) if beta else np.zeros(4)
            records = [{"overestimation": float(o), "grad_a_q_policy": 1.0 + seed,
                        "critic_gnc_term": float(t), "critic_q_term": 2.0, "reward_abs": 0.5}
                       for o, t in zip(over, term)]
            values[(beta, seed)] = over
            name = f"beta={beta:g}_seed={seed}"
            write_run(tmp_path / "sweep" / "runs" / name, "point_mass", "gnc", {"beta": beta},
                      seed, records)
    assert mechanism_report.main([str(tmp_path / "sweep"), "--out", str(tmp_path)]) == 0
    text = (tmp_path / "mechanism.md").read_text()
    gnc = np.array([values[(0.05, s)].mean() for s in range(3)])
    sac = np.array([values[(0.0, s)].mean() for s in range(3)])
    half = sps.t.ppf(0.975, 2) * gnc.std(ddof=1) / np.sqrt(3)
    assert (f"| gnc beta=0.05 | 3 | {gnc.mean():.3g} [{gnc.mean() - half:.3g}, "
            f"{gnc.mean() + half:.3g}]") in text, text
    p = sps.ttest_ind(gnc, sac, equal_var=False).pvalue
    assert p < 0.05 and f"lower ({gnc.mean() - sac.mean():+.3g}, p {p:.2f})" in text, text
    assert "| gnc beta=0.05 | value penalty" in text and "| 0.1 [0.1, 0.1] | 0.05 [0.05, 0.05] |" \
        in text, text
    assert "| gnc beta=0 | value penalty" not in text  # β = 0 has no term
    assert (tmp_path / "mechanism_point_mass.png").stat().st_size > 10000


def test_mechanism_report_bad_input_is_one_line(tmp_path, capsys):
    assert mechanism_report.main([str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such folder" in err


# --- cross_task -------------------------------------------------------------------------------

TASKS = {"a": {"gnc beta=0.05": [50.0, 60.0, 70.0, 65.0], "gnc beta=0": [55.0, 58.0, 40.0, 62.0],
               "td3": [20.0, 30.0, 25.0, 35.0]},
         "b": {"gnc beta=0.05": [0.5, 0.9, 0.7, 0.8], "gnc beta=0": [0.6, 0.4, 0.9, 0.5],
               "td3": [0.1, 0.3, 0.2, 0.0]}}
REFS = {"a": {"random": 10.0}, "b": {"random": 0.0, "best": 1.0, "best_source": "the maximum"}}


def test_cross_task_normalizes_and_aggregates_as_written(tmp_path):
    """Normalized (R - random)/(best - random), best the data's where not given; the IQM (the
    25%-trimmed mean of all runs and tasks), the probability of improvement (mean over tasks of
    P(X > Y) + P(X = Y)/2), the ratio of means to SAC, each inside its bootstrap CI."""
    normalized = cross_task.normalize(TASKS, REFS)
    assert normalized["a"]["best"] == 70.0 and normalized["a"]["best_source"] == "the best seed here"
    want = {r: np.concatenate([(np.array(TASKS["a"][r]) - 10) / 60, np.array(TASKS["b"][r])])
            for r in TASKS["a"]}
    result = cross_task.view(normalized, reps=1000)
    for r in TASKS["a"]:
        point, lo, hi = result["iqm"][r]
        np.testing.assert_allclose(point, sps.trim_mean(want[r], 0.25), rtol=1e-9)
        assert lo <= point <= hi
        np.testing.assert_allclose(result["mean"][r][0], want[r].mean(), rtol=1e-9)

    def improvement(x, y):
        return np.mean([[1.0 if a > b else 0.5 if a == b else 0.0 for b in y] for a in x])
    for other in ("gnc beta=0", "td3"):
        p = np.mean([improvement(normalized[t]["rows"]["gnc beta=0.05"],
                                 normalized[t]["rows"][other]) for t in ("a", "b")])
        got = result["probability_of_improvement"][f"gnc beta=0.05 > {other}"]
        np.testing.assert_allclose(got[0], p, rtol=1e-9)
        assert got[1] <= got[0] <= got[2]
    ratio = result["ratio_to_sac"]
    np.testing.assert_allclose(ratio["ratio"], want["gnc beta=0.05"].mean()
                               / want["gnc beta=0"].mean(), rtol=1e-9)
    assert ratio["ci95"][0] <= ratio["ratio"] <= ratio["upper95_one_sided"] <= ratio["ci95"][1]
    text = cross_task.text(normalized, result)
    assert "at most" in text and "| a | 10.00 | 70.00 (the best seed here) |" in text


def test_cross_task_reads_comparisons_and_refuses_what_it_cannot_use(tmp_path, capsys):
    """From comparison folders: a diverged seed is scored by its last finite evaluation, never
    dropped; a task without a random return is one line and exit 2."""
    out = tmp_path / "cmp"
    for env in ("a", "b"):
        for row, finals in TASKS[env].items():
            algo, _, beta = row.partition(" beta=")
            swept = {"beta": float(beta)} if beta else {}
            for seed, final in enumerate(finals):
                diverged = env == "a" and row == "td3" and seed == 1
                records = [{"eval_return": final}] + ([] if diverged else [{"eval_return": final}])
                name = f"beta={beta}_seed={seed}" if beta else f"seed={seed}"
                write_run(out / "cells" / env / algo / "runs" / name, env, algo, swept, seed,
                          records, status="diverged" if diverged else "finished")
    runlog.write_json(out / "compare.json", {"envs": ["a", "b"], "algos": ["gnc", "td3"]})
    tasks = cross_task.read_tasks([out])
    assert tasks == {e: {r: pytest.approx(v) for r, v in rows.items()} for e, rows in TASKS.items()}
    refs = tmp_path / "refs.json"
    refs.write_text(json.dumps({"a": REFS["a"]}))
    assert cross_task.main([str(out), "--references", str(refs), "--out", str(tmp_path),
                            "--reps", "200"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no random return for b" in err
    refs.write_text(json.dumps(REFS))
    assert cross_task.main([str(out), "--references", str(refs), "--out", str(tmp_path),
                            "--reps", "200"]) == 0
    assert (tmp_path / "cross_task.png").stat().st_size > 10000
    saved = json.loads((tmp_path / "cross_task.json").read_text())
    assert saved["rows"] == sorted(TASKS["a"])


def test_a_users_file_in_out_is_never_replaced(tmp_path, capsys):
    """A mechanism.md that gnc_brax did not write stays as it was (one line, exit 2); a folder
    the report made itself is rewritten on the next call."""
    write_run(tmp_path / "run", "point_mass", "sac", {}, 0,
              [{"overestimation": -1.0}, {"overestimation": -2.0}])
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "mechanism.md").write_text("my notes")
    assert mechanism_report.main([str(tmp_path / "run"), "--out", str(mine)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "mechanism.md" in err and "did not write" in err
    assert (mine / "mechanism.md").read_text() == "my notes"
    assert not (mine / "mechanism_point_mass.png").exists()  # refused before anything is written
    made = tmp_path / "made"
    for _ in range(2):
        assert mechanism_report.main([str(tmp_path / "run"), "--out", str(made)]) == 0
    assert "### point_mass" in (made / "mechanism.md").read_text()
