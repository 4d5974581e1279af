"""train.py --eval (gnc_brax.inspection) and gnc_brax.plot on one tiny training run.

The run (a smoke run of ``train.py`` through a subprocess, the env's defaults), and one inspect
command that evaluates it, renders its MP4, writes its HTML page and serves that page, are made
once for the module: the tests then check what came out.
"""
import fnmatch
import json
import re
import shutil
import struct
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import jax
import numpy as np
import pytest

from gnc_brax import plot
from gnc_brax.records import runlog
from gnc_brax.inspection import main as inspect_main, render, viewer
from gnc_brax.inspection.run import InspectError, code_changed

# Its module fixtures (runs, compiled trainers) are made once per xdist worker: keep it on one.
pytestmark = pytest.mark.xdist_group("test_inspect")

ROOT = Path(__file__).resolve().parent.parent
INSPECT = [sys.executable, "train.py"]  # train.py --eval hands over to gnc_brax.inspection
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("inspect") / "run"
    proc = subprocess.run(
        [sys.executable, "train.py", "--env", "point_mass", "--num_timesteps", "3000",
         "--num_evals", "2", "--out", str(out), "--compile_cache", ""],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out, proc.stdout


@pytest.fixture(scope="module")
def run_dir(smoke_run):
    return smoke_run[0]


def test_smoke_run_through_a_subprocess_writes_its_folder(smoke_run):
    out, stdout = smoke_run
    assert "eval" in stdout and "done: eval return" in stdout
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["env"] == "point_mass" and config["config"]["algo"] == "gnc"
    assert config["resolved"]["updates_per_transition"] == pytest.approx(8 / 16)
    assert config["versions"]["jax"] and config["device"]["platform"] == "cpu"
    lines = runlog.read_metrics(out)
    assert [m["epoch"] for m in lines] == [1, 2]
    for key in ("env_steps", "wall_s", "eval_return", "eval_return_std", "sps", "critic_loss",
                "actor_loss", "q_mean", "grad_a_q_norm"):
        assert all(m[key] is not None for m in lines), key
    assert lines[-1]["env_steps"] <= 3000
    assert (out / "params.msgpack").stat().st_size > 0
    status = json.loads((out / "status.json").read_text())
    assert status["finished"] and status["final_eval_return"] == lines[-1]["eval_return"]


@pytest.fixture(scope="module")
def gl_backend():
    return render.available_gl_backend()


@pytest.fixture(scope="module")
def inspected(run_dir, gl_backend):
    """One ``--eval`` that also renders (where OpenGL is), writes the page and serves it."""
    folder = run_dir.parent
    video, page = folder / "episode.mp4", folder / "episode.html"
    command = INSPECT + ["--eval", str(run_dir), "--html", str(page), "--serve", "--port", "0",
                         "--compile_cache", ""]
    if gl_backend:
        command += ["--render", str(video)]
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    watchdog = threading.Timer(300, proc.kill)
    watchdog.start()
    lines, served = [], None
    try:
        for line in proc.stdout:
            lines.append(line)
            found = re.search(r"serving the episode viewer at (http://127\.0\.0\.1:\d+/)", line)
            if found:
                with urllib.request.urlopen(found.group(1), timeout=30) as response:
                    served = response.read()
                break
    finally:
        watchdog.cancel()
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    assert served is not None, "".join(lines) + err
    stdout = "".join(lines)
    steps = int(re.search(r"episode 0: return \S+, (\d+) steps", stdout).group(1))
    return {"stdout": stdout, "page": page, "served": served, "steps": steps,
            "video": video if gl_backend else None}


def test_eval_gives_the_return_of_the_runs_last_evaluation(run_dir, inspected):
    last = runlog.read_metrics(run_dir)[-1]
    found = re.search(r"return: mean (\S+)\s+std (\S+)\s+min (\S+)\s+max (\S+)",
                      inspected["stdout"])
    mean, std, low, high = map(float, found.groups())
    assert mean == pytest.approx(last["eval_return"], abs=1e-3)
    assert std == pytest.approx(last["eval_return_std"], abs=1e-3)
    assert low <= mean <= high
    assert re.search(r"length: mean [\d.]+\s+min \d+\s+max \d+", inspected["stdout"])


def test_mp4_has_one_frame_per_step_and_the_robot_moves(inspected, gl_backend):
    if not gl_backend:
        pytest.skip("no OpenGL backend (EGL or OSMesa) for MuJoCo's offscreen renderer")
    import warnings
    import imageio_ffmpeg
    reader = imageio_ffmpeg.read_frames(str(inspected["video"]))
    with warnings.catch_warnings():  # as write_mp4's: ffmpeg is exec'd at once (issue 42 part 5)
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        meta = next(reader)
    width, height = meta["size"]
    frames = np.stack([np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader])
    assert len(frames) == inspected["steps"]
    assert frames.std() > 1  # not blank
    change = np.abs(frames[1:].astype(np.int16) - frames[:-1]).mean(axis=(1, 2, 3))
    assert (change > 0).mean() > 0.1, change  # the mass moves, if only at the start
    assert np.abs(frames[-1].astype(np.int16) - frames[0]).mean() > 0.05  # and gets elsewhere


def _png_size(data: bytes):
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def _network_off_prefix():
    """A fresh network namespace (only a loopback that is down) where the machine allows it."""
    unshare = shutil.which("unshare")
    if unshare and subprocess.run([unshare, "--net", "true"], capture_output=True).returncode == 0:
        return [unshare, "--net"]
    return []


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (apt-get install chromium)")
def test_page_draws_the_robot_in_headless_chromium_offline(inspected, tmp_path):
    html = inspected["page"].read_text()
    assert "://" not in html  # nothing to fetch: no URL at all
    shot = tmp_path / "shot.png"
    command = _network_off_prefix() + [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
        "--host-resolver-rules=MAP * ~NOTFOUND",  # no name resolves, even with a network
        "--window-size=800,600", "--virtual-time-budget=2000", f"--screenshot={shot}",
        inspected["page"].as_uri()]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert shot.exists(), proc.stderr
    from PIL import Image
    pixels = np.asarray(Image.open(shot).convert("RGB")).reshape(-1, 3).astype(np.float64)
    assert len(np.unique(pixels, axis=0)) > 20  # not blank, not one colour
    # The point mass's colour, shaded: a multiple of its rgba in every channel.
    scene = json.loads(re.search(r'<script id="scene" type="application/json">(.*?)</script>',
                                 html, re.S).group(1))
    rgba = np.array(scene["geoms"][0]["rgba"][:3])
    colours = pixels / 255
    scale = colours @ rgba / (rgba @ rgba)
    robot = (scale > 0.3) & (np.abs(colours - scale[:, None] * rgba).max(1) < 0.03)
    assert robot.sum() > 100, robot.sum()


def test_serve_serves_the_page_on_localhost(inspected):
    assert inspected["served"] == inspected["page"].read_bytes()


def test_plot_writes_curves_of_two_runs(run_dir, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(run_dir / runlog.CONFIG, other / runlog.CONFIG)
    with open(other / runlog.METRICS, "w") as f:
        for record in runlog.read_metrics(run_dir):
            record.update(eval_return=record["eval_return"] - 10, wall_s=2 * record["wall_s"])
            f.write(json.dumps(record) + "\n")
    out = tmp_path / "curves.png"
    proc = subprocess.run([sys.executable, "-m", "gnc_brax.plot", str(run_dir), str(other),
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    width, height = plot.FIGSIZE
    assert _png_size(out.read_bytes()) == (int(width * plot.DPI), int(height * plot.DPI))


def test_plot_never_replaces_a_curves_png_it_did_not_write(run_dir, tmp_path, capsys,
                                                           monkeypatch):
    """Issue 54: ``plot RUN`` replaced a user's RUN/curves.png (and then named it ours in the
    manifest), and the default ./curves.png of several runs was replaced silently. Ours is
    replaced; theirs refused in one line; a file the user names with --out outside a run's
    folder is theirs to replace."""
    from gnc_brax.records import manifest
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    manifest._write(run, {k: v for k, v in manifest.entries(run).items() if k != "curves.png"})
    (run / "curves.png").write_bytes(b"mine")
    assert plot.main([str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did not write" in err, err
    assert (run / "curves.png").read_bytes() == b"mine"
    (run / "curves.png").unlink()
    assert plot.main([str(run)]) == 0 and (run / "curves.png").stat().st_size > 1000
    assert plot.main([str(run)]) == 0  # ours: replaced
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    (here / "curves.png").write_bytes(b"mine")
    assert plot.main([str(run_dir), str(run_dir)]) == 2  # the default, in a folder not ours
    assert "did not write" in capsys.readouterr().err
    assert (here / "curves.png").read_bytes() == b"mine"
    assert plot.main([str(run_dir), str(run_dir), "--out", "curves.png"]) == 0  # named: theirs
    assert (here / "curves.png").stat().st_size > 1000


def _bad_runs(run_dir: Path, root: Path):
    missing = root / "missing"
    not_a_run = root / "not_a_run"
    not_a_run.mkdir()
    corrupt = root / "corrupt"
    shutil.copytree(run_dir, corrupt)
    params = corrupt / runlog.PARAMS
    params.write_bytes(params.read_bytes()[:1000])
    unfinished = root / "unfinished"
    shutil.copytree(run_dir, unfinished)
    (unfinished / runlog.PARAMS).unlink()
    runlog.write_json(unfinished / runlog.STATUS, {"finished": False})
    swapped = root / "swapped"  # issue 54: another run's params of the same shape, scored
    shutil.copytree(run_dir, swapped)
    from flax import serialization
    state = serialization.msgpack_restore((swapped / runlog.PARAMS).read_bytes())
    other = jax.tree_util.tree_map(lambda x: np.asarray(x) * 0.5, state)
    (swapped / runlog.PARAMS).write_bytes(serialization.msgpack_serialize(other))
    return [(missing, "no such run folder"), (not_a_run, "is not a run folder"),
            (corrupt, "params.msgpack is corrupt"), (unfinished, "the run has not finished"),
            (swapped, "params.msgpack is not the file this run wrote")]


def test_bad_run_folder_is_one_line_and_exit_2(run_dir, tmp_path, capsys):
    for folder, message in _bad_runs(run_dir, tmp_path):
        assert inspect_main(["--eval", str(folder), "--compile_cache", ""]) == 2, folder
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("train.py --eval: error: "), err
        assert message in err, err


def test_bad_input_through_the_command_is_one_line_and_exit_2(tmp_path):
    proc = subprocess.run(INSPECT + ["--eval", str(tmp_path / "nope")], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "Traceback" not in proc.stderr


def test_plot_of_a_missing_run_is_one_line_and_exit_2(tmp_path, capsys):
    assert plot.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such run folder" in err, err


def test_no_opengl_is_one_line_not_a_traceback(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)
    monkeypatch.setattr(render, "gl_backend_works", lambda backend: False)
    with pytest.raises(InspectError) as error:
        render.choose_gl_backend()
    assert error.value.exit_code == 1 and "no OpenGL" in str(error.value)
    assert "\n" not in str(error.value)


def test_a_differing_reevaluation_names_the_commits():
    from gnc_brax.records.provenance import code_version
    now = code_version()
    other = {"code": {"git_commit": "0123456789abcdef", "dirty": False}}
    assert "trained at commit 0123456789ab" in code_changed(other)
    assert "code changed" in code_changed({})  # a run from before commits were recorded
    if now["git_commit"] and not now["dirty"]:
        assert "same commit" in code_changed({"code": now})


def test_viewer_page_is_package_data_with_the_scene_placeholder():
    template = viewer.page_template()  # FileNotFoundError where viewer.html is missing or renamed
    assert template.startswith("<!doctype html>") and template.rstrip().endswith("</html>")
    assert template.count(viewer.SCENE_PLACEHOLDER) == 1
    page = viewer.viewer_page({"title": "</script>"}).decode()
    assert viewer.SCENE_PLACEHOLDER not in page and '{"title":"\\u003c/script\\u003e"}' in page
    # A non-editable install ships only the package data that pyproject.toml names.
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]
    assert any(fnmatch.fnmatch(viewer.PAGE, pattern)
               for pattern in package_data.get("gnc_brax.inspection", [])), package_data
