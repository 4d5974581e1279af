"""The two readers of many runs: ``gnc_brax.mechanism_report`` (what GNC changed, per task) and
``gnc_brax.cross_task`` (one verdict across tasks, rliable), on folders written here by hand,
against the same numbers computed again with NumPy and SciPy."""
import json

import numpy as np
import pytest
from scipy import stats as sps

from gnc_brax import cross_task, mechanism_report
from gnc_brax.records import runlog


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
    # A sweep's own folder (train.py --sweep: config.json and runs/) is one task, its rows as
    # the comparison reads the same members: the diverged seed too.
    sweeps = [out / "cells" / env / algo for env in ("a", "b") for algo in ("gnc", "td3")]
    for folder in sweeps:
        runlog.write_json(folder / runlog.CONFIG,
                          {"config": {"env": folder.parent.name, "algo": folder.name}})
    assert cross_task.read_tasks(sweeps) == tasks
    assert cross_task.main([str(out / "cells"), "--references", str(refs), "--out",
                            str(tmp_path), "--reps", "200"]) == 2
    assert "neither a comparison's folder" in capsys.readouterr().err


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


# --- offline_report ---------------------------------------------------------------------------

def write_offline_cell(folder, scores_per_seed, diverged=()):
    """An offline cell of len(scores_per_seed) seeds, each a curve of normalized scores."""
    for seed, curve in enumerate(scores_per_seed):
        run = folder / "runs" / f"seed={seed}"
        run.mkdir(parents=True)
        for i, score in enumerate(curve):
            runlog.append_metrics(run, {"epoch": i + 1, "updates": 1000 * (i + 1),
                                        "eval_return": None if score is None else 3 * score + 7,
                                        "normalized_score": score})
        runlog.write_json(run / runlog.STATUS,
                          {"status": "diverged" if seed in diverged else "finished",
                           "finished": seed not in diverged})
    runlog.write_json(folder / runlog.CONFIG, {"config": {"algo": folder.name}})


OFFLINE = {  # dataset -> algo -> every seed's final score (curves rise to it)
    "point_mass-medium": {"gnc-bc": [60.0, 62.0, 61.0, 63.0, 59.0],
                          "td3-bc": [20.0, 50.0, 30.0, 45.0, 25.0],
                          "iql": [80.0, 82.0, 81.0, 79.0, 83.0],
                          "bcq": [61.0, 60.0, 62.0, 58.0, 64.0]},
    "point_mass-expert": {"gnc-bc": [95.0, 96.0, 97.0, 94.0, 98.0],
                          "td3-bc": [90.0, 91.0, 89.0, 92.0, 90.5],
                          "iql": [70.0, 99.0, 85.0, 60.0, 97.0],
                          "bcq": [96.0, 95.5, 97.0, 94.5, 95.0]},
}


def test_offline_report_scores_tests_and_aggregates_as_written(tmp_path):
    """Each cell's mean [95% CI] (Student's t), GNC-BC against each baseline by Welch's t and
    Brown-Forsythe, rliable's IQM (the 25%-trimmed mean over every seed of every dataset) and
    the ranking; gnc-bc read from appendix-g for the own table; a diverged seed counted."""
    from gnc_brax import offline_report
    for dataset, algos in OFFLINE.items():
        for algo, finals in algos.items():
            curves = [[f / 2, f] for f in finals]
            write_offline_cell(tmp_path / "cells" / "appendix-g" / dataset / algo, curves,
                               diverged=(2,) if (dataset, algo) == ("point_mass-expert", "iql")
                               else ())
            if algo != "gnc-bc":
                write_offline_cell(tmp_path / "cells" / "own" / dataset / algo, curves)
    assert offline_report.main([str(tmp_path / "cells"), "--out", str(tmp_path / "out"),
                                "--reps", "500"]) == 0
    text = (tmp_path / "out" / "offline.md").read_text()
    for dataset, algos in OFFLINE.items():
        for algo, finals in algos.items():
            x = np.array(finals)
            half = sps.t.ppf(0.975, 4) * x.std(ddof=1) / np.sqrt(5)
            assert f"{x.mean():.1f} [{x.mean() - half:.1f}, {x.mean() + half:.1f}]" in text
    g, t = np.array(OFFLINE["point_mass-medium"]["gnc-bc"]), np.array(
        OFFLINE["point_mass-medium"]["td3-bc"])
    p = sps.ttest_ind(g, t, equal_var=False).pvalue
    spread = sps.levene(g, t, center="median").pvalue
    assert p < 0.05 and spread < 0.05  # higher and tighter: held
    assert f"td3-bc held (score higher, p {p:.3f}; spread tighter)" in text, text
    for dataset, algos in OFFLINE.items():  # every verdict, from SciPy's two tests again
        g = np.array(algos["gnc-bc"])
        words = []
        for b in ("td3-bc", "iql", "bcq"):
            x = np.array(algos[b])
            p_r = sps.ttest_ind(g, x, equal_var=False).pvalue
            p_s = sps.levene(g, x, center="median").pvalue
            ret = "n.d." if p_r >= 0.05 else ("higher" if g.mean() > x.mean() else "lower")
            spr = "n.d." if p_s >= 0.05 else ("tighter" if g.std() < x.std() else "wider")
            verdict = ("not held" if "lower" in (ret,) or spr == "wider" else
                       "held" if (ret, spr) == ("higher", "tighter") else "n.d.")
            words.append(f"{b} {verdict} (score {ret}, p {p_r:.3f}; spread {spr})")
        assert f"| {'; '.join(words)} |" in text, (words, text)
    assert "iql not held" in text  # iql's 81 is above gnc-bc's 61
    assert "(1 diverged)" in text  # the iql cell's diverged seed, counted in its cell
    assert "(unfinished)" not in text  # a diverged seed has ended
    result = json.loads((tmp_path / "out" / "offline.json").read_text())
    for setting in ("appendix-g", "own"):
        agg = result[setting]["aggregate"]
        for algo in ("gnc-bc", "td3-bc", "iql", "bcq"):
            every = np.concatenate([OFFLINE[d][algo] for d in sorted(OFFLINE)])
            assert agg["iqm"][algo][0] == pytest.approx(sps.trim_mean(every, 0.25), rel=1e-6)
            assert agg["iqm"][algo][1] <= agg["iqm"][algo][0] <= agg["iqm"][algo][2]
        assert agg["ranking"][0] == max(agg["iqm"], key=lambda a: agg["iqm"][a][0])
    assert "gnc-bc: the cells of setting appendix-g" in text
    # The second half's change: final minus the score at half the updates (here f - f/2).
    halves = [np.mean([np.mean(OFFLINE[d][a]) / 2 for d in OFFLINE])
              for a in ("gnc-bc", "td3-bc", "iql", "bcq")]  # the report's order
    assert ("| second half's change (mean over datasets) | "
            + " | ".join(f"{h:+.1f}" for h in halves) + " |") in text, text
    assert (tmp_path / "out" / "offline_own_point_mass.png").stat().st_size > 10000


def test_a_nan_final_evaluation_is_scored_by_the_last_finite_one_and_counted(tmp_path):
    from gnc_brax import offline_report
    cell = tmp_path / "cells" / "own" / "point_mass-medium" / "gnc-bc"
    write_offline_cell(cell, [[10.0, 20.0, 30.0], [11.0, 21.0, 31.0], [12.0, 22.0, None]])
    offline_report.report(tmp_path / "cells", tmp_path / "out", reps=100)
    x = np.array([30.0, 31.0, 22.0])  # the third seed's last finite evaluation
    half = sps.t.ppf(0.975, 2) * x.std(ddof=1) / np.sqrt(3)
    assert (f"{x.mean():.1f} [{x.mean() - half:.1f}, {x.mean() + half:.1f}] (1 NaN final "
            f"evaluation)") in (tmp_path / "out" / "offline.md").read_text()


def test_an_unfinished_cell_is_said(tmp_path):
    from gnc_brax import offline_report
    cell = tmp_path / "cells" / "own" / "point_mass-medium" / "gnc-bc"
    write_offline_cell(cell, [[1.0, 2.0]] * 3)
    runlog.write_json(cell / "runs" / "seed=1" / runlog.STATUS, {"status": "stopped",
                                                                  "finished": False})
    started = tmp_path / "cells" / "own" / "point_mass-medium" / "td3-bc"
    started.mkdir()
    runlog.write_json(started / runlog.CONFIG, {"config": {"algo": "td3-bc"}})  # no run yet
    offline_report.report(tmp_path / "cells", tmp_path / "out", reps=100)
    text = (tmp_path / "out" / "offline.md").read_text()
    assert "(unfinished)" in text
    assert "no evaluation yet (left out): own/point_mass-medium/td3-bc" in text


def test_offline_report_refuses_a_user_file_and_bad_input(tmp_path, capsys):
    from gnc_brax import offline_report
    write_offline_cell(tmp_path / "cells" / "own" / "point_mass-medium" / "gnc-bc",
                       [[1.0, 2.0], [2.0, 3.0]])
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "offline.md").write_text("my notes")
    assert offline_report.main([str(tmp_path / "cells"), "--out", str(tmp_path / "out")]) == 2
    assert (tmp_path / "out" / "offline.md").read_text() == "my notes"
    assert offline_report.main([str(tmp_path / "nope"), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "did not write" in err[0] and "no such folder" in err[1], err
