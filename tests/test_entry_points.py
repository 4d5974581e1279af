"""Every entry point, fed arbitrary flags and values (hypothesis), exits 0, 2 or 3 with at most
one line on stderr, never a traceback: ``train.py`` (training, ``--eval``, ``--offline``),
``python -m gnc_brax.datasets``, ``gnc_brax.compare``, ``gnc_brax.plot`` and
``gnc_brax.inspection``. What would train, collect or compile is stubbed: the parsing and
every check before it run for real (issue 29)."""
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

VALUES = st.one_of(st.sampled_from(["0", "-1", "nan", "inf", "1e15", "abc", "", " ", "point_mass",
                                    "gnc", "gnc-bc", "sac", "beta=0,0.1", "all", "true",
                                    "/nonexistent", "/dev/null", "/", ".", "3.5", "random",
                                    "x.png", "x.onnx", "tensorboard,,wandb", "\n", "--help"]),
                   st.text(max_size=6))


def train_main(argv):
    import train
    return train.main(argv)


def datasets_main(argv):
    from gnc_brax.datasets.__main__ import main
    return main(argv)


def compare_main(argv):
    from gnc_brax import compare
    return compare.main(argv, print_fn=lambda _: None)


def plot_main(argv):
    from gnc_brax import plot
    return plot.main(argv)


def inspection_main(argv):
    from gnc_brax.inspection.cli import main
    return main(argv)


ENTRY_POINTS = {
    "train.py": (train_main, [], ["--env", "--algo", "--num_envs", "--num_timesteps", "--beta",
                                  "--seed", "--sweep", "--seeds", "--out", "--devices",
                                  "--logger", "--runs_per_batch", "--resume", "--overwrite",
                                  "--compile_cache", "--checkpoint_every"]),
    "train.py --eval": (train_main, ["--eval"], ["--episodes", "--seed", "--render", "--html",
                                                 "--port", "--serve", "--onnx"]),
    "train.py --offline": (train_main, ["--offline"], ["--env", "--algo", "--beta", "--seeds",
                                                       "--expert_return", "--random_return",
                                                       "--out", "--logger"]),
    "datasets": (datasets_main, ["make"], ["--env", "--kind", "--size", "--out",
                                           "--collect_envs", "--medium_fraction", "--algo"]),
    "compare": (compare_main, [], ["--envs", "--algos", "--seeds", "--sweep", "--out",
                                   "--num_timesteps", "--flags"]),
    "plot": (plot_main, [], ["--out", "--labels"]),
    "inspection": (inspection_main, [], ["--eval", "--onnx", "--episodes", "--seed"]),
}


@pytest.fixture
def stubbed(monkeypatch, tmp_path):
    """Nothing trains, collects, evaluates or exports; the working folder is empty."""
    import gnc_brax.offline.cli as offline_cli
    import gnc_brax.offline.collect as collect
    import gnc_brax.run.runner as runner
    import gnc_brax.sweeps as sweeps
    from gnc_brax.inspection import export, cli as inspection_cli
    monkeypatch.setattr(runner, "train_run", lambda *a, **k: None)
    monkeypatch.setattr(sweeps, "run_sweep", lambda *a, **k: {"table": [], "diverged": []})
    monkeypatch.setattr(offline_cli, "train_offline", lambda *a, **k: {"diverged": []})
    monkeypatch.setattr(collect, "make_datasets", lambda *a, **k: {})
    monkeypatch.setattr(inspection_cli, "run_inspect", lambda args: 0)
    monkeypatch.setattr(export, "export_onnx", lambda *a, **k: None)
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(pairs=st.lists(st.tuples(st.integers(0, 99), VALUES), max_size=4),
       positional=st.lists(VALUES, max_size=2))
@example(pairs=[(0, "nan")], positional=["/nonexistent"])
@example(pairs=[(10, "tensorboard,,wandb")], positional=[])  # train.py's --logger, deep in parse
@example(pairs=[(9, "0"), (2, "1e15")], positional=[])
def test_no_entry_point_ends_in_a_traceback(stubbed, capsys, name, pairs, positional):
    main, lead, flags = ENTRY_POINTS[name]
    argv = list(lead) + list(positional) + [x for i, v in pairs for x in (flags[i % len(flags)], v)]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's --help and usage errors
        code = e.code
    err = capsys.readouterr().err
    assert code in (0, 2, 3), (name, argv, code, err)
    if code != 0:
        assert err.count("\n") <= 1 or err.startswith("usage:"), (name, argv, err)
        assert "Traceback" not in err, (name, argv, err)



@pytest.mark.parametrize("module", ["gnc_brax.inspection", "gnc_brax.compare",
                                    "gnc_brax.datasets", "gnc_brax.plot", "gnc_brax.cross_task",
                                    "gnc_brax.mechanism_report", "gnc_brax.offline_report"])
def test_each_program_names_itself_in_its_help(module):
    """``python -m X --help`` says ``usage: python -m X``, the command the user typed
    (``gnc_brax.inspection`` said ``usage: train.py --eval`` until 2026-12-24)."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.startswith(f"usage: python -m {module}"), out
