"""A newcomer's first hour (issue 30): a long compile says it is alive, a run stopped before
training leaves no folder, "compiled ..." lines come as each program finishes, labels say
what their numbers are, a signal's line starts below a progress bar, run folders of
``dmc/TASK`` do not nest. (The printed lines of a real run: test_first_minutes.py.)"""
import io
import json
import time

import jax
import pytest

from gnc_brax import stats
from gnc_brax.records import compile_times, runfolder, runlog
from gnc_brax.run import programs


class SlowLowered:
    """A lowered program whose compile takes ``seconds``; ``cache_hit``: as read from XLA's
    persistent cache (the event JAX records on the compiling thread)."""

    def __init__(self, seconds, cache_hit=False):
        self.seconds, self.cache_hit = seconds, cache_hit

    def compile(self, options=None):
        time.sleep(self.seconds)
        if self.cache_hit:
            jax.monitoring.record_event("/jax/compilation_cache/cache_hits")
        return "compiled"


def test_a_long_compile_says_it_is_alive_every_so_often(monkeypatch):
    monkeypatch.setattr(programs, "HEARTBEAT_FIRST_S", 0.1)
    monkeypatch.setattr(programs, "HEARTBEAT_S", 0.1)
    lines = []
    p = programs.CompileWatch(lines.append, 2)
    start = time.perf_counter()
    p.submit("train_epoch", SlowLowered(0.45), start)
    beat = p.start_heartbeat(start)
    assert p.get("train_epoch") == "compiled"
    beat.join(2.0)
    alive = [line for line in lines if line.startswith("still compiling the training epoch")]
    assert 2 <= len(alive) <= 5 and "s so far: alive" in alive[0], lines
    assert "Very slow compile?" in alive[0]
    assert not beat.is_alive()  # it ends with the compiles


def test_a_long_compile_says_how_long_it_took_here_before(monkeypatch, tmp_path):
    """The estimate: the seconds of this machine's last real compile of the same program (env,
    algorithm, machine, versions), kept beside XLA's cache; a cache hit (seconds) is not one."""
    monkeypatch.setattr(programs, "HEARTBEAT_FIRST_S", 0.1)
    monkeypatch.setattr(programs, "HEARTBEAT_S", 0.1)
    past = compile_times.CompileTimes("toy gnc x1", folder=str(tmp_path))
    watch = programs.CompileWatch([].append, 2, past)
    start = time.perf_counter()
    watch.submit("train_epoch", SlowLowered(0.2), start)
    watch.get("train_epoch")
    assert past.before("train_epoch") == pytest.approx(watch.seconds["train_epoch"], abs=0.051)
    table = json.loads(past.path.read_text())
    (key,) = table
    table[key] = 212.0  # as a humanoid's epoch took on a CPU
    past.path.write_text(json.dumps(table))
    watch = programs.CompileWatch([].append, 2, past)
    watch.submit("train_epoch", SlowLowered(0.05, cache_hit=True), time.perf_counter())
    watch.get("train_epoch")
    assert past.before("train_epoch") == 212.0  # read from the cache: no new estimate
    assert compile_times.CompileTimes("toy sac x1", folder=str(tmp_path)).before(
        "train_epoch") is None  # another algorithm's program is not this one
    lines = []
    watch = programs.CompileWatch(lines.append, 2, past)
    start = time.perf_counter()
    watch.submit("train_epoch", SlowLowered(0.35), start)
    watch.submit("evaluate", SlowLowered(0.35), start)  # never compiled here: no estimate
    beat = watch.start_heartbeat(start)
    watch.get("train_epoch"), watch.get("evaluate")
    beat.join(2.0)
    alive = [line for line in lines if line.startswith("still compiling")]
    assert alive and "; here before: the training epoch 212s;" in alive[0], lines
    assert "evaluation " not in alive[0].split("here before")[1]
    # With the cache off (no folder), nothing is kept and nothing is estimated.
    off = compile_times.CompileTimes("toy gnc x1", folder="")
    off.record("train_epoch", 5.0)
    assert off.path is None and off.before("train_epoch") is None


def test_compiled_lines_come_as_each_program_finishes():
    lines = []
    p = programs.CompileWatch(lines.append, 2)
    start = time.perf_counter()
    p.submit("evaluate", SlowLowered(0.05), start)
    p.submit("train_epoch", SlowLowered(0.3), start)
    time.sleep(0.15)  # nobody has asked for either
    assert lines == [f"compiled the evaluation ({p.seconds['evaluate']:.1f}s after compilation "
                     f"started)"]
    p.get("train_epoch")
    p.get("evaluate")
    assert [line.split(" (")[0] for line in lines] == ["compiled the evaluation",
                                                       "compiled the training epoch"]


def test_a_run_stopped_before_training_leaves_no_folder(tmp_path):
    out = tmp_path / "run"
    with runfolder.claim(out, fresh=True):
        runlog.write_json(out / "config.json", {"config": {}, "hyper": {}})
        runlog.write_json(out / "status.json", {"finished": False})
        assert runfolder.discard_untrained(out, created=True) == \
            f"nothing was trained yet; removed {out}"
    assert not out.exists()
    # A folder the user made stays (empty); one holding a file of theirs stays whole.
    mine = tmp_path / "mine"
    mine.mkdir()
    with runfolder.claim(mine, fresh=True):
        runlog.write_json(mine / "config.json", {"config": {}, "hyper": {}})
        assert "is empty again" in runfolder.discard_untrained(mine, created=False)
    assert mine.is_dir() and not list(mine.iterdir())
    (mine / "notes.txt").write_text("mine")
    runlog.write_json(mine / "config.json", {"config": {}, "hyper": {}})
    assert runfolder.discard_untrained(mine, created=False) == \
        f"nothing was trained yet ({mine})"
    assert (mine / "notes.txt").read_text() == "mine"


def test_sizes_and_spreads_say_what_they_are():
    assert runlog.format_bytes(3.3 * 2**20) == "3.3 MiB"
    assert runlog.format_bytes(1.9 * 2**30) == "1.90 GiB"
    assert runlog.format_bytes(512) == "512 B"
    words = stats.spread_words([2, 2])
    assert "each seed of 2" in words and "needs 3 seeds" in words and "from 3" not in words
    line = runlog.progress_line(1, 2, {"env_steps": 10, "sps": 5.0, "eval_return": 3.0,
                                       "eval_return_std": 1.0, "wall_s": 2.0}, 20, 2.0)
    assert "eval 3.0 (std 1.0)" in line and "±" not in line


def test_a_signal_line_starts_below_an_open_progress_bar(capfd):
    from gnc_brax.run import interrupts
    from gnc_brax.run.console import Console

    class Terminal(io.StringIO):
        def isatty(self):
            return True
    console = Console(Terminal())
    console.progress("[1/4] epoch", 0.25)
    interrupts.say("train.py: stopped by signal 2")
    console.close()
    interrupts.say("train.py: done")
    assert capfd.readouterr().err == "\ntrain.py: stopped by signal 2\ntrain.py: done\n"


@pytest.mark.parametrize("env", ["dmc/CartpoleBalance", "my_pkg.envs:make_env"])
def test_default_run_folders_do_not_nest(env):
    from types import SimpleNamespace
    from gnc_brax.cli import default_out
    out = default_out(SimpleNamespace(env=env, algo="gnc"))
    assert out.startswith("runs/") and out.count("/") == 1 and ":" not in out, out


def test_the_steps_shown_are_the_steps_the_run_makes(tmp_path):
    """--num_timesteps goes down to whole epochs: the header and every progress line show the
    total the run will reach (the last line reads N/N), and say the budget was rounded."""
    import gnc_brax
    lines = []
    tiny = dict(num_envs=8, num_timesteps=170, num_evals=2, batch_size=16,
                grad_updates_per_step=1, min_replay_size=16, num_eval_envs=2, episode_length=10,
                max_replay_size=64, hidden_size=8, critic_layers=1, policy_layers=1)
    _, _, last = gnc_brax.train("point_mass", out=str(tmp_path / "run"), print_fn=lines.append,
                                **tiny)
    made = int(last["env_steps"])
    assert made < 170  # 16 prefill + 2 epochs of whole vectorized steps: 160
    header = next(line for line in lines if line.startswith("gnc (β = 0.05) on point_mass"))
    assert f" {made} steps (--num_timesteps 170 down to whole epochs)" in header, header
    progress = [line for line in lines if line.startswith("[")]
    assert progress and progress[-1].startswith(f"[2/2] steps {made}/{made} "), progress
    swept = []  # a sweep's header too
    gnc_brax.sweep("point_mass", seeds=2, out=str(tmp_path / "sweep"), print_fn=swept.append,
                   **tiny)
    assert any(f"8 envs and {made} steps per run" in line for line in swept), swept


def test_the_header_of_a_beta_0_run_says_it_is_sacs_update():
    """Issue 54: the README's ``sac`` run (gnc at β = 0) was headed "gnc on ...": the header
    names β, and at 0 that the update is SAC's."""
    from gnc_brax.run.runner import algo_label
    assert algo_label("gnc", {"beta": 0.0}) == "gnc (β = 0: SAC's update)"
    assert algo_label("gnc", {"beta": 0.05}) == "gnc (β = 0.05)"
    assert algo_label("gnc-vp", {"beta": 0.0}) == "gnc-vp (β = 0: SAC's update)"
    assert algo_label("td3", {"lr_actor": 3e-4}) == "td3"  # β is the gnc family's alone
