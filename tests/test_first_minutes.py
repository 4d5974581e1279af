"""What a user sees in the first minutes (issue 18): compile lines and the CPU note, rates and
ETA, the terminal's progress bar, plots that say what they draw, --help's defaults, datasets of
whole episodes. (Ctrl-C at any moment: tests/test_interrupts.py.)"""
import io
import os
import re
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import train
from gnc_brax import stats
from gnc_brax.run.console import CLEAR, Console, show_progress
from tests.test_golden import ONLINE

ROOT = Path(__file__).resolve().parent.parent


def test_a_run_says_what_it_compiles_then_its_wall_clock_rate_and_eta(tmp_path, capsys):
    assert train.main(ONLINE + ["--algo", "gnc", "--out", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "compiling init, prefill, the start-state redraw, the training epoch and the " \
           "evaluation side by side" in out
    for program in ("init", "prefill", "training epoch", "evaluation"):
        assert re.search(rf"compiled the {program} \(\d+\.\ds after compilation started\)", out)
    epochs = [line for line in out.splitlines() if line.startswith("[")]
    assert len(epochs) == 2 and all(" steps/s " in line and "left ~" in line for line in epochs)
    assert "GPU-sized" not in out  # point_mass suits a CPU


def seconds(text: str) -> int:
    """format_duration's "1m03s" or "37s" -> seconds."""
    m = re.fullmatch(r"(?:(\d+)m)?(\d+)s", text)
    return int(m.group(1) or 0) * 60 + int(m.group(2))


def test_a_resume_compiles_only_what_it_runs_and_every_line_reads_one_clock(tmp_path, capsys):
    """Issue 30: a resume neither inits nor prefills, so it compiles three programs and says
    so; "training starts/resumes Ns after ..." and each epoch's "wall" are one clock (the old
    "wall" started after the imports and read less than the start-up line before it)."""
    run = str(tmp_path / "run")
    assert train.main(ONLINE + ["--algo", "gnc", "--out", run, "--checkpoint_every", "1"]) == 0
    first = capsys.readouterr().out
    assert train.main(["--resume", run, "--num_timesteps", "136"]) == 0
    again = capsys.readouterr().out
    assert "compiling the start-state redraw, the training epoch and the evaluation side by " \
           "side" in again
    assert "compiled the init" not in again and "compiled the prefill" not in again
    assert len(re.findall(r"compiled the \w", again)) == 3, again
    starts = float(re.search(r"training starts (\d+\.\d)s after the call", first).group(1))
    walls = [seconds(w) for w in re.findall(r"  wall (\S+)  ", first)]
    assert len(walls) == 2 and starts - 0.5 <= walls[0] <= walls[1], (starts, walls)
    at = re.search(r"training resumes \d+\.\ds after the call, at (\S+) of the run's wall "
                   r"clock", again).group(1)
    resumed = [seconds(w) for w in re.findall(r"  wall (\S+)  ", again)]
    assert len(resumed) == 1 and walls[1] <= seconds(at) <= resumed[0], (walls, at, resumed)


def test_an_offline_run_shows_its_normalized_score_or_says_why_not(tmp_path, capsys):
    """Issue 30: the score was only in metrics.jsonl; without references the line said "nan"."""
    import json
    from tests.test_golden import OFFLINE, tiny_dataset
    data = str(tiny_dataset(tmp_path / "tiny.hdf5"))
    out = tmp_path / "scored"
    assert train.main(["--offline", data, *OFFLINE, "--algo", "td3-bc", "--out", str(out),
                       "--random_return", "1", "--expert_return", "3"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == len(records) == 2
    for line, record in zip(lines, records):
        expected = 100 * (record["eval_return"] - 1) / (3 - 1)  # D4RL's score, by hand
        assert f"normalized score mean {expected:.1f}" in line, line
    assert train.main(["--offline", data, *OFFLINE, "--algo", "td3-bc", "--out",
                       str(tmp_path / "unscored")]) == 0
    out = capsys.readouterr().out
    assert "no normalized score: the dataset records no random and expert returns" in out
    assert "nan" not in out and "normalized score mean" not in out


def test_a_gpu_sized_env_on_a_cpu_gets_one_note(capsys):
    from envs import get_spec
    from gnc_brax.run.runner import cpu_hint
    assert jax.default_backend() == "cpu"
    lines = []
    cpu_hint(get_spec("humanoid"), lines.append)
    cpu_hint(get_spec("point_mass"), lines.append)
    cpu_hint(get_spec("humanoid"), lines.append, 16)  # a few envs, as the README's dmc example
    assert len(lines) == 1
    assert "humanoid with 1024 envs is a GPU-sized job" in lines[0]
    assert "Very slow compile" in lines[0]
    assert "python train.py --env point_mass" in lines[0]


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_the_progress_bar_is_redrawn_in_place_on_a_terminal_and_plain_in_a_log():
    log = io.StringIO()
    console = Console(log)
    show_progress(console, "[1/2] epoch", 0.5)
    console("a line")
    show_progress(console, "[2/2] epoch", 1.0)
    assert log.getvalue() == "[1/2] epoch\na line\n[2/2] epoch\n"

    tty = FakeTerminal()
    console = Console(tty)
    show_progress(console, "[1/2] epoch", 0.5)
    console("a line")
    show_progress(console, "[2/2] epoch", 1.0)
    console("done")
    bar = "[##########..........] [1/2] epoch"
    assert tty.getvalue() == (CLEAR + bar + CLEAR + "a line\n" + bar + CLEAR
                              + "[####################] [2/2] epoch\n" + "done\n")
    # A library caller's plain function gets plain lines.
    lines = []
    show_progress(lines.append, "[1/2] epoch", 0.5)
    assert lines == ["[1/2] epoch"]


def test_plots_draw_ci_bands_only_from_three_seeds_and_span_the_data(tmp_path):
    x = [1, 2, 3]
    two = {"sac": {"x": x, "runs": [[0.0, 50.0, 90.0], [10.0, 60.0, 100.0]]}}
    shown = stats.plot_curves(tmp_path / "two.png", two, "point_mass")
    assert shown["bands"] == 0 and shown["lines"] == 3  # the mean and each seed, thin
    assert "each seed" in shown["title"] and "95% CI" in shown["title"]
    lo, hi = shown["ylim"]
    assert -10 < lo <= 0 and 100 <= hi < 110  # the data's range, not t(1) = 12.7 CIs
    three = {"sac": {"x": x, "runs": [[0.0, 50.0, 90.0], [10.0, 60.0, 100.0],
                                      [5.0, 55.0, 95.0]]}}
    shown = stats.plot_curves(tmp_path / "three.png", three, "point_mass")
    assert shown["bands"] == 1 and shown["title"] == "point_mass: mean and 95% CI"
    final = stats.plot_final_vs_param(tmp_path / "beta.png", "beta",
                                      {"": {0.0: [80.0, 90.0], 0.1: [85.0, 95.0]}}, "hopper",
                                      quantity="final normalized score")
    assert final["bands"] == 0 and final["ylabel"].startswith("final normalized score (")
    assert "each seed" in final["ylabel"]


def test_help_shows_every_default_and_every_sweepable_name(capsys):
    from gnc_brax.config import ALGOS, hyper_fields
    for argv in (["--help"], ["--offline", "x.hdf5", "--help"]):
        with pytest.raises(SystemExit):
            train.main(argv)
        text = " ".join(capsys.readouterr().out.split())
        assert "[default: None]" not in text and "default: the env's" not in text
    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = " ".join(capsys.readouterr().out.split()).split("show this help message")[1]
    names = list(hyper_fields(ALGOS))
    assert f"({', '.join(names)})" in text  # --sweep's list, from the fields themselves
    assert "--episode_length N time limit per episode (the env's) [default: 1000; point_mass, " \
           "point_mass_mjx, point_mass_edge: 100; drift: 50]" in text
    assert "[default: 0.005]" in text.split("--tau_actor")[1].split("--")[0]
    for flag in ("--checkpoint_every", "--keep_checkpoints", "--compile_cache"):
        assert "default" in text.split(flag + " ")[1].split(" --")[0], flag
    # The sweeps guide's list of sweepable names is the same set.
    readme = " ".join((ROOT / "docs" / "sweeps-and-comparisons.md").read_text().split())
    listed = readme.split("All runs are one vmapped program: ")[1].split(" are traced")[0]
    assert set(re.findall(r"`(\w+)`", listed)) == set(names)


def test_datasets_collect_whole_episodes_and_report_finished_ones_only():
    from gnc_brax.offline.collect import finished_return, policy_words, whole_episode_envs
    notes = []
    assert whole_episode_envs(2000, 100, None, notes.append) == 20  # not 256 8-step fragments
    assert whole_episode_envs(10**6, 1000, None, notes.append) == 256
    assert not notes
    assert whole_episode_envs(2000, 100, 256, notes.append) == 256  # as asked, but said
    assert len(notes) == 1 and "8 steps each" in notes[0] and "--collect_envs 20" in notes[0]
    mean, n = finished_return(np.array([10.0, np.nan, 20.0]))
    assert (mean, n) == (15.0, 2)
    with np.errstate(all="raise"):  # no "Mean of empty slice"
        mean, n = finished_return(np.array([np.nan, np.nan]))
    assert np.isnan(mean) and n == 0
    assert "unknown (no episode finished" in policy_words({"policy_return": mean,
                                                           "policy_episodes": 0})
    assert policy_words({"policy_return": 15.0, "policy_episodes": 2}) == \
        "policy return 15.00 over 2 finished episodes"


def test_an_offline_run_times_its_first_updates_on_a_copy():
    """Where the first evaluation is far off, 100 updates on a copy give the rate at once; the
    state handed in is not changed."""
    from envs import make as make_env
    from gnc_brax.config import default_hyper, make_hyper
    from gnc_brax.offline.cli import PROBE_FROM, PROBE_UPDATES, OfflineRuns
    from gnc_brax.offline_config import OfflineConfig
    from gnc_brax.offline_loop import make_offline_train, to_device
    from gnc_brax.records import datasets
    from tests.test_golden import tiny_dataset
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        data = datasets.load(tiny_dataset(Path(tmp) / "tiny.hdf5"))
    config = OfflineConfig(algo="td3-bc", env="point_mass", batch_size=8, hidden_size=16,
                           num_eval_envs=2, episode_length=10, num_updates=5000,
                           eval_every=PROBE_FROM)
    trainer = make_offline_train(config, make_env("point_mass"), data.obs_size,
                                 data.action_size)
    device_data = to_device(data, config.normalize_obs)
    hyper = jax.tree_util.tree_map(lambda x: x[None], make_hyper("td3-bc",
                                                                 default_hyper("td3-bc")))
    state = jax.vmap(trainer.init)(jax.random.PRNGKey(0)[None], hyper)
    before = jax.device_get(state)
    kind = lambda config: OfflineRuns(config, trainer, device_data, {}, [], 1, True, None, None)
    steps, seconds = kind(config).probe(state, lambda line: None)
    assert steps == PROBE_UPDATES and seconds > 0
    jax.tree_util.tree_map(np.testing.assert_array_equal, before, jax.device_get(state))
    short = OfflineConfig(algo="td3-bc", env="point_mass", eval_every=PROBE_FROM - 1,
                          num_updates=2 * PROBE_FROM)
    assert kind(short).probe(state, lambda line: None) is None  # its first line comes soon


def test_the_heartbeat_speaks_after_a_silence_in_any_phase(monkeypatch):
    """Issue 42 part 3: a line whenever the command has been silent for HEARTBEAT_S, naming
    the phase and, where known, how long it took before; none while lines come."""
    import train
    from gnc_brax.run import console
    monkeypatch.setattr(console, "HEARTBEAT_S", 30.0)
    # An earlier in-process command of another process's id mutes only itself.
    assert train.main(["--env", "point_mass", "--process_id", "1", "--num_processes", "1"]) == 2
    console.doing("training an epoch", "the last took 4m12s")
    start = console._PHASE["since"]
    console._PHASE["last_line"] = start
    assert console.due(start + 29.0) is None
    assert console.due(start + 95.0) == "still training an epoch (1m35s so far; the last took " \
                                         "4m12s)"
    console._PHASE["last_line"] = start + 90.0  # a line came meanwhile
    assert console.due(start + 95.0) is None
    # Issue 54: from inside a compiled CPU epoch, how far it is: 250 of 1000 steps in 60 s,
    # the report 10 s old: 180 - 10 s left.
    from gnc_brax import epoch_progress
    monkeypatch.setattr(epoch_progress, "_NOW", dict(epoch_progress._NOW))
    epoch_progress._NOW.update(since=start, done=250, total=1000, at=start + 60.0)
    console._PHASE["last_line"] = start
    assert console.due(start + 70.0) == (
        "still training an epoch (1m10s so far; the last took 4m12s; 25% of its steps done, "
        "about 2m50s left)")
    epoch_progress.ended()
    console.doing(None)
    assert console.due(start + 1e4) is None


def test_train_py_is_never_silent_from_launch(tmp_path):
    """With a 2 s heartbeat, the tiny run's imports, tracing and compiles each speak."""
    import subprocess
    done = subprocess.run([sys.executable, str(ROOT / "train.py"), "--env", "point_mass",
                           "--num_envs", "4", "--num_timesteps", "416", "--num_evals", "2",
                           "--out", str(tmp_path / "run"), "--compile_cache", ""],
                          cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, GNC_BRAX_HEARTBEAT_S="2"))
    assert done.returncode == 0, done.stderr[-2000:]
    still = [line for line in done.stdout.splitlines() if line.startswith("still ")]
    assert any("tracing and compiling the programs" in line for line in still), done.stdout


def test_the_heartbeat_names_the_epoch_while_its_results_are_awaited(monkeypatch, tmp_path):
    """An epoch's call only dispatches: the run trains while its metrics are fetched. The
    heartbeat says so then, not "writing the records" (seen in a CPU sweep's first epoch: six
    minutes of "still writing the records and the checkpoint" while it trained)."""
    from gnc_brax.records import checkpoint
    from gnc_brax.run import console
    from gnc_brax import distributed
    from gnc_brax.run.driver import RunDriver
    seen = []
    real = distributed.to_host
    monkeypatch.setattr(distributed, "to_host",
                        lambda tree: (seen.append(console._PHASE["what"]), real(tree))[1])
    with RunDriver(tmp_path, checkpoint.Schedule(), resume_hint="", identity={}) as driver:
        for compiling in (True, False):
            driver.timed(lambda: (None, {"x": np.zeros(())}), compiling=compiling)
    assert seen == ["compiling and running the first epoch", "training an epoch"], seen


def test_the_api_is_never_silent_either(monkeypatch, tmp_path):
    """Issue 54: gnc_brax.train was silent for 76-102 s while it compiled and for a whole CPU
    epoch (train.py's heartbeat was the command's alone): the caller's print_fn hears it, over
    the call only."""
    import gnc_brax
    from gnc_brax.run import console
    monkeypatch.setattr(console, "HEARTBEAT_S", 1.0)
    lines = []
    gnc_brax.train("point_mass", num_envs=4, num_timesteps=416, num_evals=2, hidden_size=16,
                   out=str(tmp_path / "run"), print_fn=lines.append)
    still = [line for line in lines if line.startswith("still ")]
    assert still, lines
    after = len(lines)
    console.doing("something after the call")
    time.sleep(2.5)
    assert len(lines) == after, lines[after:]  # the call's print_fn, not the caller's later code
    console.doing(None)
