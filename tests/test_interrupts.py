"""Ctrl-C and SIGTERM at any moment of a command (issue 18): during the imports, compiling,
training (once and twice), printing a line, a sweep's first epoch, an offline run and making a dataset. Each exits
128 + N within seconds (not a SIGSEGV, not a traceback, not after the compiles finish) with one
last line saying what was kept.

GNC_BRAX_INTERRUPT_TRIES=10 repeats every moment ten times (CI's slow step does)."""
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gnc_brax.run.interrupts import ECHO_S
from tests.test_golden import LONG_OFFLINE, LONG_ONLINE, ONLINE, replaced, tiny_dataset

ROOT = Path(__file__).resolve().parent.parent
TRIES = int(os.environ.get("GNC_BRAX_INTERRUPT_TRIES", "1"))
EXIT_WITHIN_S = 20  # a generous bound: the old crash came at once, the old wait after 90 s


class Command:
    """A command started in its own process, its output read as it comes."""

    def __init__(self, argv, cache: bool = True):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if not cache:  # a real compile to interrupt
            env.pop("JAX_COMPILATION_CACHE_DIR", None)
            env["GNC_BRAX_COMPILE_CACHE"] = ""
        self.proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines, self._seen, self.done = [], threading.Condition(), False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            with self._seen:
                self.lines.append(line.rstrip("\n"))
                self._seen.notify_all()
        with self._seen:
            self.done = True
            self._seen.notify_all()

    def wait_for(self, text: str, timeout: float = 300) -> None:
        with self._seen:
            ok = self._seen.wait_for(lambda: any(text in line for line in self.lines)
                                     or self.done, timeout)
        assert ok and any(text in line for line in self.lines), \
            f"no line with {text!r}:\n" + "\n".join(self.lines[-20:])

    def send(self, sig=signal.SIGINT, after: float = 0.0) -> None:
        time.sleep(after)
        assert self.proc.poll() is None, "ended before the signal:\n" + "\n".join(self.lines)
        self.proc.send_signal(sig)
        self.sent = time.perf_counter()

    def ended(self, sig=signal.SIGINT) -> str:
        """Waits for the exit; checks its code, that it came soon, and its output; -> last line."""
        try:
            code = self.proc.wait(timeout=EXIT_WITHIN_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            pytest.fail(f"still running {EXIT_WITHIN_S}s after signal {sig}:\n"
                        + "\n".join(self.lines[-20:]))
        time.sleep(0.2)  # the reader's last lines
        text = "\n".join(self.lines)
        assert code == 128 + sig, f"exit {code} (negative: killed by that signal):\n{text}"
        assert "Traceback" not in text and "Segmentation" not in text, text
        return self.lines[-1]


TRAIN = [sys.executable, str(ROOT / "train.py")]


def online(tmp_path, *flags):
    return TRAIN + LONG_ONLINE + ["--algo", "gnc", "--out", str(tmp_path / "run"), *flags]


def while_importing(tmp_path):
    c = Command(online(tmp_path))
    c.send(after=1.0)  # importing jax and brax takes longer than this
    assert "stopped by signal 2; nothing was written" in c.ended()


def while_compiling(tmp_path, sig=signal.SIGINT):
    c = Command(online(tmp_path), cache=False)
    c.wait_for("compiling init")
    c.send(sig, after=1.0)
    assert f"stopped by signal {sig}; nothing was trained yet; removed" in c.ended(sig)
    assert not (tmp_path / "run").exists()  # no folder that --eval or --resume can't use


def while_training(tmp_path):
    c = Command(online(tmp_path, "--checkpoint_every", "1"))
    c.wait_for("2/400]")
    c.send()
    last = c.ended()
    assert "stopped by signal 2 after epoch" in last and "--resume" in last, last


LONG_EPOCH = """
import time
from gnc_brax.run import interrupts
interrupts.install("probe")
with interrupts.deferred(lambda signum: print("stop asked", flush=True), lambda: "epoch 5 kept"):
    print("in the loop", flush=True)
    time.sleep(120)  # an epoch far longer than the test waits
"""


def twice_in_a_long_epoch(tmp_path):
    """The first signal asks the loop to stop at the epoch's end; a second one does not wait
    for it. (A real epoch of the tiny env ends before the second signal could come.)"""
    c = Command([sys.executable, "-c", LONG_EPOCH])
    c.wait_for("in the loop")
    c.send()
    c.wait_for("again to stop at once")
    c.wait_for("stop asked")
    time.sleep(ECHO_S + 0.1)
    c.send()
    assert c.ended() == "probe: stopped by signal 2; epoch 5 kept"


def test_one_signal_delivered_twice_is_one_stop_request():
    """GNU timeout sends its SIGTERM to the command and then to its own process group: the
    command may see it twice within microseconds. That is one request (the epoch ends with its
    checkpoint), not "again": a cut-off GPU call lost its last epoch's checkpoint so (the H100
    call of 2026-12-22 06:16, walker2d's ddpg). A real second signal still stops at once."""
    c = Command([sys.executable, "-c", LONG_EPOCH])
    c.wait_for("in the loop")
    c.send(signal.SIGTERM)
    c.wait_for("again to stop at once")
    c.send(signal.SIGTERM)  # within ECHO_S of the first
    time.sleep(1.0)
    assert c.proc.poll() is None, "the echo of the first signal ended the process"
    c.send(signal.SIGTERM)
    assert c.ended(signal.SIGTERM) == "probe: stopped by signal 15; epoch 5 kept"


PRINTING = """
from gnc_brax.run import interrupts
from gnc_brax.run.console import Console
interrupts.install("probe")
console = Console()
console("printing")
i = 0
while True:  # the main thread always inside a line (the heartbeat's, an epoch's)
    console(f"line {i}")
    i += 1
"""


def while_printing(tmp_path):
    """The signal's line comes whole, last, after every whole line printed before it (CI once
    saw it inside a line, then an empty last line: print() writes text and newline apart)."""
    c = Command([sys.executable, "-c", PRINTING])
    c.wait_for("printing")
    c.send(after=0.3)
    assert c.ended() == "probe: stopped by signal 2; nothing was written"
    lines = c.lines[1:-1]
    assert lines and all(line == f"line {i}" for i, line in enumerate(lines)), lines[-3:]


def sweep_first_epoch(tmp_path):
    c = Command(online(tmp_path, "--sweep", "beta=0.05,0.1"), cache=False)
    c.wait_for("started in")
    c.send(after=0.5)
    # Its first epoch compiles and trains at once: stopped in it, nothing was trained, and the
    # folder goes, as a single run's does while it compiles (the one host loop's rule).
    assert "stopped by signal 2; nothing was trained yet; removed" in c.ended()
    assert not (tmp_path / "run").exists()


def offline_run(tmp_path, moment):
    data = tiny_dataset(tmp_path / "tiny.hdf5")
    c = Command(TRAIN + ["--offline", str(data), *LONG_OFFLINE, "--algo", "gnc-bc", "--out",
                         str(tmp_path / "off")], cache=moment != "compile")
    if moment == "compile":
        c.wait_for("compiling init")
        c.send(after=2.0)
        assert "stopped by signal 2" in c.ended()
    else:
        c.wait_for("[2/")
        c.send()
        assert "stopped by signal 2 after epoch" in c.ended()


def making_a_dataset(tmp_path):
    c = Command([sys.executable, "-m", "gnc_brax.datasets", "make", "--env", "point_mass",
                 "--kind", "random", "--size", "4000", "--out", str(tmp_path)], cache=False)
    c.wait_for("collecting")
    c.send(after=0.5)
    assert "stopped by signal 2; no dataset was written" in c.ended()
    assert not list(tmp_path.glob("*.hdf5"))


MOMENTS = {
    "importing": while_importing,
    "compiling": while_compiling,
    "compiling, SIGTERM": lambda p: while_compiling(p, signal.SIGTERM),
    "training": while_training,
    "training, twice": twice_in_a_long_epoch,
    "printing a line": while_printing,
    "a sweep's first epoch": sweep_first_epoch,
    "offline, compiling": lambda p: offline_run(p, "compile"),
    "offline, training": lambda p: offline_run(p, "train"),
    "making a dataset": making_a_dataset,
}


@pytest.mark.parametrize("moment", list(MOMENTS))
@pytest.mark.parametrize("attempt", range(TRIES))
def test_a_signal_at_any_moment_exits_cleanly(moment, attempt, tmp_path):
    MOMENTS[moment](tmp_path)


def test_ctrl_c_after_the_pipe_s_reader_died_keeps_the_checkpoint(tmp_path):
    """Issue 42 part 2: `train.py ... | tee log`, Ctrl-C: tee dies of it too, and the next line
    was a BrokenPipeError that cost the checkpoint. Now the output is dropped, the stop's
    promise is kept (a checkpoint, exit 130), console.log says what happened and holds the
    lines that followed, and --resume continues."""
    # 20 epochs, not LONG_ONLINE's 400: the resume below trains what is left of the run.
    argv = TRAIN + replaced(ONLINE, num_timesteps=16 + 40 * 20, num_evals=20) + [
        "--algo", "gnc", "--out", str(tmp_path / "run"), "--checkpoint_every", "1"]
    proc = subprocess.Popen(argv, cwd=ROOT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    for line in proc.stdout:  # the reader goes once training runs
        if "2/20]" in line:
            break
    proc.stdout.close()
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    run = tmp_path / "run"
    log = (run / "console.log").read_text()
    assert "the output closed" in log and "Broken pipe" in log, log
    assert "stopped by signal 2 after epoch" in log and "Traceback" not in log, log
    assert any(p.is_dir() for p in (run / "checkpoints").iterdir())
    resumed = subprocess.run(TRAIN + ["--resume", str(run), "--compile_cache", ""], cwd=ROOT,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]


def test_ctrl_c_through_a_pipe_says_so_on_the_terminal(tmp_path):
    """Issue 54: Ctrl-C through `train.py ... 2>&1 | tee log` (tee ends with it) showed
    nothing: the stop's notice and the resume line went to console.log alone. The command runs
    here with a pseudo-terminal as its controlling terminal and its output into a pipe whose
    reader leaves as the signal comes: the notice, and then the line that says how to resume,
    reach the terminal; console.log has them too."""
    import fcntl
    import pty
    import termios
    argv = TRAIN + replaced(ONLINE, num_timesteps=16 + 40 * 20, num_evals=20) + [
        "--algo", "gnc", "--out", str(tmp_path / "run"), "--checkpoint_every", "1"]
    master, slave = pty.openpty()
    proc = subprocess.Popen(argv, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, pass_fds=(slave,),
                            preexec_fn=lambda: fcntl.ioctl(slave, termios.TIOCSCTTY, 0))
    os.close(slave)
    for line in proc.stdout:
        if "2/20]" in line:
            break
    proc.stdout.close()  # tee, ended by the same Ctrl-C
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130
    shown = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the terminal's last writer has gone
            break
        if not chunk:
            break
        shown += chunk
    os.close(master)
    shown = shown.decode(errors="replace")
    notice = shown.find("signal 2: stopping at the end of this epoch")
    resume = shown.find("continue with: python train.py --resume")
    assert 0 <= notice < resume, shown
    log = (tmp_path / "run" / "console.log").read_text()
    assert "ended with the signal" in log and "continue with" in log, log


def test_a_script_piped_to_a_reader_that_left_trains_to_the_end(tmp_path):
    """The same for gnc_brax.train(print_fn=print) in a script whose stdout reader is gone."""
    script = (f"import gnc_brax\n"
              f"gnc_brax.train('point_mass', num_envs=4, num_timesteps=400, num_evals=4, "
              f"batch_size=16, grad_updates_per_step=2, hidden_size=16, num_eval_envs=4, "
              f"buffer_size=400, learning_starts=32, out={str(tmp_path / 'run')!r})\n"
              f"print('done', flush=True)\n")
    r, w = os.pipe()
    os.close(r)  # a reader that is already gone
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, stdout=w,
                          stderr=subprocess.PIPE, text=True, timeout=300)
    os.close(w)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert (tmp_path / "run" / "params.msgpack").is_file()
    assert "done: eval return" in (tmp_path / "run" / "console.log").read_text()


FAR_FROM_ITS_END = """
import time
from gnc_brax import epoch_progress
from gnc_brax.run import interrupts
interrupts.install("probe")
with interrupts.deferred(lambda signum: print("stop asked", flush=True), lambda: "epoch 5 kept"):
    epoch_progress.started()
    time.sleep(0.5)
    epoch_progress.reached({done}, 1000)  # the compiled epoch's report
    print("in the loop", flush=True)
    time.sleep(120)
"""


def test_a_first_signal_far_from_the_epochs_end_stops_at_once():
    """Issue 54: a CPU epoch can run for minutes; the first Ctrl-C does not wait for an end
    more than STOP_WAIT_S away (its pace from the epoch's own reports): it stops now, keeping
    the last checkpoint, and says why."""
    c = Command([sys.executable, "-c", FAR_FROM_ITS_END.format(done=5)])  # 0.5% in 0.5 s
    c.wait_for("in the loop")
    c.send()
    assert c.ended() == "probe: stopped by signal 2; epoch 5 kept"
    shown = "\n".join(c.lines)
    assert "too long to wait: stopping now" in shown and "stop asked" not in shown, shown


def test_a_first_signal_near_the_epochs_end_waits_for_it_and_says_how_long():
    c = Command([sys.executable, "-c", FAR_FROM_ITS_END.format(done=990)])  # 99% in 0.5 s
    c.wait_for("in the loop")
    c.send()
    c.wait_for("stop asked")
    shown = "\n".join(c.lines)
    assert "end of this epoch, with a checkpoint (its end in about 0s)" in shown, shown
    time.sleep(ECHO_S + 0.1)
    c.send()
    assert c.ended() == "probe: stopped by signal 2; epoch 5 kept"
