"""Runs that never resume the wrong thing: --overwrite replaces a whole run (and only ours),
checkpoints are verified against their run, a run folder is locked, sweep names are exact, a torn
metrics line is survived, and bad input or a full disk is one line."""
import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import pytest

import train
from gnc_brax.records import checkpoint, runlog
from gnc_brax.config import ConfigError, TrainConfig, default_hyper
from gnc_brax.run.runner import Interrupted, train_run

TINY = dict(env="point_mass", algo="gnc", num_envs=16, batch_size=64, grad_updates_per_step=4,
            hidden_size=32, num_eval_envs=8, buffer_size=4000, learning_starts=160,
            normalize_obs=True, num_timesteps=160 + 4 * 16 * 10, num_evals=4,
            episode_length=15)  # test_checkpoint's runs: the session's compile cache serves both
FLAGS = [f"--{k}={v}" for k, v in TINY.items()] + ["--compile_cache", "",
                                                    "--checkpoint_every", "1"]
EVERY = dict(checkpoints=checkpoint.Schedule(every=1))
QUIET = dict(print_fn=lambda _: None)


def digest(path: Path) -> str:
    """Every file's name and bytes (the lock file aside: it holds no data)."""
    h = hashlib.sha256()
    for p in sorted(Path(path).rglob("*")):
        if p.is_file() and p.name != ".lock":
            h.update(str(p.relative_to(path)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """A run stopped after epoch 2 of 4, a checkpoint after each epoch."""
    out = tmp_path_factory.mktemp("safety") / "stopped"
    with pytest.raises(Interrupted):
        train_run(TrainConfig(**TINY), default_hyper("gnc"), out, stop_after_epochs=2,
                  **EVERY, **QUIET)
    return out


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def refused(folder: Path, capsys, *message: str) -> str:
    """``--resume folder``: exit 2, one line holding every part of ``message``, nothing
    changed."""
    before = digest(folder)
    assert train.main(["--resume", str(folder), "--compile_cache", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and all(m in err for m in message), err
    assert digest(folder) == before
    return err


def test_overwrite_replaces_the_whole_run_and_only_a_run(stopped, tmp_path, capsys):
    run = copy(stopped, tmp_path / "run")
    # A seed-7 run over the seed-0 one, stopped after its epoch 1, then resumed: it continues
    # the seed-7 run (the old run's checkpoint of epoch 2 is gone) and ends as a seed-7 run
    # that was never stopped.
    with pytest.raises(Interrupted):
        train_run(TrainConfig(**{**TINY, "seed": 7}), default_hyper("gnc"), run, overwrite=True,
                  stop_after_epochs=1, **EVERY, **QUIET)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        ".gnc_brax_manifest.json", "1"]
    assert train.main(["--resume", str(run), "--compile_cache", ""]) == 0
    whole = tmp_path / "whole7"
    train_run(TrainConfig(**{**TINY, "seed": 7}), default_hyper("gnc"), whole, **QUIET)
    assert (run / "params.msgpack").read_bytes() == (whole / "params.msgpack").read_bytes()
    assert [m["epoch"] for m in runlog.read_metrics(run)] == [1, 2, 3, 4]
    capsys.readouterr()
    # A folder that is not ours is never emptied, with or without --overwrite.
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    assert train.main(FLAGS + ["--out", str(foreign), "--overwrite"]) == 2
    assert "not a gnc_brax run (thesis.tex)" in capsys.readouterr().err
    assert sorted(p.name for p in foreign.iterdir()) == ["thesis.tex"]  # no lock file either


USERS_FILES = [".git/HEAD", "runs/mine/thesis_data.bin", "results_final.csv",
               "hyperparams_notes.json", ".myenv/bin/python", "notes.json", "report.html",
               "experiment.log", "episode.mp4", "checkpoints_backup/1.tar"]


# Issue 40 part 1: the user's files that an adversarial pass saw deleted, their names like ours.
LOOKALIKES = ["summary.md", "summary.csv", "curves.png", "loss_vs_step.png",
              ".config.json.backup1", "events.out.tfevents.123.myhost.mylogger",
              "checkpoints/best_model.pkl", "wandb/my_notes.txt", "runs/other_tool_run/x"]


@pytest.mark.parametrize("user_file", USERS_FILES + LOOKALIKES)
def test_overwrite_never_removes_a_file_no_run_wrote(stopped, tmp_path, capsys, user_file):
    """A run folder with one file of the user's beside the run's own: --overwrite is refused,
    naming that file, and nothing in the folder changes (issue 29's cases)."""
    run = copy(stopped, tmp_path / "run")
    (run / user_file).parent.mkdir(parents=True, exist_ok=True)
    (run / user_file).write_text("the user's")
    before = digest(run)
    assert train.main(FLAGS + ["--out", str(run), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "also holds files that gnc_brax did not write" in err, err
    assert user_file.split("/")[0] in err
    assert digest(run) == before and (run / user_file).read_text() == "the user's"


def test_overwrite_removes_everything_a_run_or_sweep_wrote(stopped, tmp_path):
    """What our runs wrote, by their manifests (records, checkpoints, loggers' files, a sweep's
    members, summary and plots, a torn temporary of an atomic write), is removed; a member of
    runs/ that no manifest names is the user's."""
    from gnc_brax.records import manifest, runfolder
    root = tmp_path / "sweep"
    root.mkdir()
    manifest.start(root)
    runlog.write_json(root / "config.json", runlog.read_config(stopped))
    for member in ("beta=0_seed=0", "beta=0.1_seed=0"):
        manifest.enter(manifest.subfolder(root, "runs"), member, "folder")
        copy(stopped, root / "runs" / member)
    for name in ("summary.csv", "summary.md", "curves.png", "return_vs_beta.png",
                 "events.out.tfevents.1.host", "wandb_run.json"):
        manifest.enter(root, name)
        (root / name).write_text("ours")
    (root / ".metrics.jsonl.k2j3l4m5").write_text("a torn atomic write")
    manifest.enter(root, "metrics.jsonl")
    manifest.enter(manifest.subfolder(root, "wandb"), "run-1", "tree")
    (root / "wandb" / "run-1").mkdir()
    (root / "wandb" / "run-1" / "run-1.wandb").write_text("W&B's")
    assert runfolder.is_run_folder(root)
    with runfolder.claim(root, fresh=True, overwrite=True):
        assert sorted(p.name for p in root.iterdir()) == [manifest.NAME, runfolder.LOCK]
    # A folder under runs/ that runs/'s manifest does not name is the user's: refused, untouched.
    runlog.write_json(root / "config.json", runlog.read_config(stopped))
    manifest.enter(manifest.subfolder(root, "runs"), "beta=0_seed=0", "folder")
    copy(stopped, root / "runs" / "beta=0_seed=0")
    (root / "runs" / "mine").mkdir()
    (root / "runs" / "mine" / "data.bin").write_text("years of work")
    with pytest.raises(ConfigError, match=r"runs/mine/"):
        with runfolder.claim(root, fresh=True, overwrite=True):
            pass
    assert (root / "runs" / "mine" / "data.bin").read_text() == "years of work"
    assert (root / "runs" / "beta=0_seed=0" / "config.json").exists()




def test_a_users_lock_file_is_neither_taken_nor_deleted(tmp_path, capsys):
    """A fresh run into a folder holding only the user's .lock: refused, the file untouched
    (the lock is ours only where the manifest names it)."""
    out = tmp_path / "run"
    out.mkdir()
    (out / ".lock").write_text("my lock")
    for overwrite in ([], ["--overwrite"]):
        assert train.main(FLAGS + ["--out", str(out)] + overwrite) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and ".lock" in err, err
    assert [p.name for p in out.iterdir()] == [".lock"]
    assert (out / ".lock").read_text() == "my lock"


def test_a_users_lock_file_in_a_run_to_resume_is_refused_in_its_words(stopped, tmp_path,
                                                                     capsys):
    """Issue 54: the refusal told a --resume to "pick another --out"; its folder is its own."""
    from gnc_brax.records import manifest
    run = copy(stopped, tmp_path / "run")
    manifest._write(run, {k: v for k, v in manifest.entries(run).items() if k != ".lock"})
    (run / ".lock").write_text("my lock")
    err = refused(run, capsys, "holds a .lock that gnc_brax did not write", "then resume")
    assert "--out" not in err, err


def test_a_folder_from_before_manifests_resumes_but_is_not_overwritten(stopped, tmp_path,
                                                                         capsys):
    """The rule for folders written before 2026-12-21: a resume starts a manifest (it deletes
    nothing); --overwrite refuses them, saying how to clear it."""
    from gnc_brax.records import manifest
    old = copy(stopped, tmp_path / "old")
    for p in old.rglob(manifest.NAME):
        p.unlink()
    before = digest(old)
    assert train.main(FLAGS + ["--out", str(old), "--overwrite"]) == 2
    assert "has no manifest" in capsys.readouterr().err and digest(old) == before
    assert train.main(["--resume", str(old), "--compile_cache", ""]) == 0
    assert [m["epoch"] for m in runlog.read_metrics(old)] == [1, 2, 3, 4]
    assert manifest.kept(old) and "config.json" in manifest.entries(old)
    # Its old checkpoints, found when checkpoints/ got a manifest, stay ours (a later resume
    # reads them), not a user's folders of a checkpoint's name.
    assert checkpoint.latest(old) == 4 and "2" in manifest.found(old / "checkpoints")


def test_a_checkpoint_is_verified_against_its_run(stopped, tmp_path, capsys):
    # A flipped bit in the array data.
    flipped = copy(stopped, tmp_path / "flipped")
    data = [p for p in (flipped / "checkpoints" / "2" / "state").rglob("*")
            if p.is_file() and p.parent.name == "d"]
    biggest = max(data, key=lambda p: p.stat().st_size)
    raw = bytearray(biggest.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    biggest.write_bytes(bytes(raw))
    # (Where the bit lands in a compressed block, the read itself fails: damage either way.)
    refused(flipped, capsys, "checkpoints/2 is damaged", "refusing it")
    # One array's recorded sha256 altered: the data no longer matches its record.
    altered = copy(stopped, tmp_path / "altered")
    record = altered / "checkpoints" / "2" / "progress" / "metadata"
    progress = json.loads(record.read_text())
    first = sorted(progress["checksums"])[0]
    progress["checksums"][first] = "0" * 64
    record.write_text(json.dumps(progress))
    refused(altered, capsys, "checkpoints/2 is damaged", "differ from their recorded sha256")
    # A checkpoint folder renamed from 2 to 26.
    renamed = copy(stopped, tmp_path / "renamed")
    (renamed / "checkpoints" / "2").rename(renamed / "checkpoints" / "26")
    refused(renamed, capsys, "checkpoints/26 is not a checkpoint gnc_brax wrote")  # no entry
    from gnc_brax.records import manifest
    edited = json.loads((renamed / "checkpoints" / manifest.NAME).read_text())
    edited["entries"]["26"] = "tree"  # its manifest edited to match too
    (renamed / "checkpoints" / manifest.NAME).write_text(json.dumps(edited))
    refused(renamed, capsys, "records epoch 2, not 26")
    # config.json edited: another algo of the same family, another beta, another algo family.
    for key, value, message in (("algo", "gnc-vp", "config.algo: 'gnc' in the checkpoint, "
                                                   "'gnc-vp' in this run"),
                                ("beta", 0.2, "hyper.beta: 0.05 in the checkpoint, 0.2 in this run"),
                                ("algo", "sac", "are not those of its algo sac")):
        edited = copy(stopped, tmp_path / f"edited_{key}_{value}")
        info = json.loads((edited / "config.json").read_text())
        info["config" if key == "algo" else "hyper"][key] = value
        (edited / "config.json").write_text(json.dumps(info))
        refused(edited, capsys, message)
    # A finished run: nothing to resume (status.json is not rewritten with nulls).
    finished = copy(stopped, tmp_path / "finished")
    (finished / "status.json").write_text('{"finished": true}')
    refused(finished, capsys, "is finished, nothing to resume")


def _set(path, edit):
    info = json.loads((path / "config.json").read_text())
    edit(info)
    (path / "config.json").write_text(json.dumps(info))


def _line(path, name, number, text):
    """Line ``number`` (from 1) of ``path/name`` replaced by ``text``."""
    lines = (path / name).read_text().splitlines()
    lines[number - 1] = text
    (path / name).write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("damage, says", [
    (lambda p: _set(p, lambda i: i["run"]["checkpoint"].update(every=0)),
     "config.json: field run.checkpoint.every: input should be greater than 0"),
    (lambda p: _set(p, lambda i: i["run"]["checkpoint"].update(keep=-1)),
     "field run.checkpoint.keep: input should be greater than 0"),
    (lambda p: (p / "config.json").write_text("{not json"), "config.json: not JSON"),
    (lambda p: (p / "config.json").write_text("[1, 2]"), "config.json: not a JSON object"),
    # Issue 40 part 2: what an adversarial pass edited in, each a traceback before.
    (lambda p: _set(p, lambda i: i.update(given="xyz")), "config.json: field given: input "
     "should be a valid dictionary"),
    (lambda p: _set(p, lambda i: i.update(run=[])), "config.json: field run: input should be"),
    (lambda p: _set(p, lambda i: i["config"].update(num_envs="16")),
     "config.json: field config.num_envs: input should be a valid integer, got '16'"),
    (lambda p: _set(p, lambda i: i["config"].update(normalize_obs=1)),
     "field config.normalize_obs: input should be a valid boolean"),
    (lambda p: _set(p, lambda i: i["hyper"].update(beta="0.05")), "field hyper.beta: input "
     "should be a valid number"),
    (lambda p: _line(p, "metrics.jsonl", 1, "{}"), "metrics.jsonl: line 1: field epoch: field "
     "required"),
    (lambda p: _line(p, "metrics.jsonl", 1, '{"epoch": null}'), "line 1: field epoch: input "
     "should be a valid integer"),
    (lambda p: _line(p, "metrics.jsonl", 1, '{"epoch": "x"}'), "line 1: field epoch"),
    (lambda p: _line(p, "metrics.jsonl", 1, "42"), "metrics.jsonl: line 1: not a JSON object"),
    (lambda p: _line(p, "metrics.jsonl", 1, "[1, 2]"), "line 1: not a JSON object"),
    (lambda p: (p / "status.json").write_text('{"finished": "no"}'), "status.json: field "
     "finished: input should be a valid boolean"),
    # The budget lowered by hand below the checkpoint (2 epochs done): not "done".
    (lambda p: _set(p, lambda i: i["config"].update(num_evals=1,
                                                    num_timesteps=160 + 16 * 10)),
     "its checkpoint is of epoch 2, past the 1 epochs"),
])
def test_a_damaged_config_json_is_refused_on_resume(stopped, tmp_path, capsys, damage, says):
    """Issue 29: config.json is checked as flags are, before anything is written."""
    run = copy(stopped, tmp_path / "run")
    damage(run)
    refused(run, capsys, says)


def test_a_truncated_checkpoint_is_one_line_and_no_traceback(stopped, tmp_path):
    """Issue 40 part 2: the refusal was right, but orbax's reads still in flight then printed
    'RuntimeError: Event loop is closed' tracebacks after it (only a whole process shows it)."""
    import subprocess
    import sys
    run = copy(stopped, tmp_path / "run")
    biggest = max((p for p in (run / "checkpoints" / "2").rglob("*") if p.is_file()),
                  key=lambda p: p.stat().st_size)
    os.truncate(biggest, biggest.stat().st_size // 3)
    done = subprocess.run([sys.executable, "train.py", "--resume", str(run), "--compile_cache",
                           ""], cwd=Path(train.__file__).parent, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    assert done.stderr.count("\n") == 1 and "is damaged" in done.stderr, done.stderr[-2000:]


def test_closed_loop_reports_are_dropped_before_the_first_read(stopped, tmp_path, monkeypatch,
                                                               capsys):
    """The test above, made certain: CI once saw those reports printed, since they can come from
    tensorstore's threads before the failure reaches us. The drop must be there when orbax's
    first read starts, and drop only that report."""
    import sys
    seen, printed = [], []
    monkeypatch.setattr(sys, "unraisablehook", lambda report: printed.append(report.exc_value))
    real = checkpoint._manager

    def watched(*a, **k):
        manager = real(*a, **k)
        restore = manager.restore

        def first_read(*a, **k):
            seen.append(getattr(sys.unraisablehook, "drops_closed_loop", False))
            return restore(*a, **k)
        manager.restore = first_read
        return manager
    monkeypatch.setattr(checkpoint, "_manager", watched)
    run = copy(stopped, tmp_path / "run")
    biggest = max((p for p in (run / "checkpoints" / "2").rglob("*") if p.is_file()),
                  key=lambda p: p.stat().st_size)
    os.truncate(biggest, biggest.stat().st_size // 3)
    assert train.main(["--resume", str(run), "--compile_cache", ""]) == 2
    assert "is damaged" in capsys.readouterr().err
    assert len(seen) == 2 and all(seen), seen  # progress, then the arrays
    for error in (RuntimeError("Event loop is closed"), RuntimeError("another"), ValueError()):
        sys.unraisablehook(type("Report", (), {"exc_value": error})())
    assert [str(e) for e in printed] == ["another", ""]


def test_a_user_file_in_a_checkpoint_is_never_deleted(stopped, tmp_path, capsys):
    """Issue 54: checkpoint rotation on --resume, and --overwrite, deleted a user's file inside
    a checkpoint (the manifest named the checkpoint as a whole tree). A checkpoint is sealed
    once written: its rotation spares the one holding a user's file, saying so, and --overwrite
    refuses it."""
    run = copy(stopped, tmp_path / "run")
    (run / "checkpoints" / "1" / "my_notes.txt").write_text("mine")
    assert train.main(["--resume", str(run), "--compile_cache", ""]) == 0
    out = capsys.readouterr().out
    assert (run / "checkpoints" / "1" / "my_notes.txt").read_text() == "mine"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()
                  if not p.name.startswith(".")) == ["1", "3", "4"]  # 2 rotated away, 1 spared
    assert "checkpoints/1 is kept past the 2 newest checkpoints" in out and "my_notes.txt" in out
    (run / "checkpoints" / "4" / "state" / "more_notes.txt").write_text("mine too")
    (run / "checkpoints" / "1" / "my_notes.txt").unlink()
    before = digest(run)
    assert train.main(FLAGS + ["--out", str(run), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checkpoints/4/state/more_notes.txt" in err, err
    assert digest(run) == before


def test_a_resume_never_replaces_a_user_file_of_a_name_it_writes(stopped, tmp_path, capsys):
    """Issue 54: --resume replaced a params.msgpack the manifest does not name (a sweep's, its
    summary.csv, curves.png, pbt.json... and a member's params.msgpack): refused at once, in one
    line naming them, nothing changed. A file of another name is left alone and resumes."""
    run = copy(stopped, tmp_path / "run")
    (run / runlog.PARAMS).write_bytes(b"mine")
    refused(run, capsys, "params.msgpack", "did not write")
    from gnc_brax.records import manifest, runfolder
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    manifest.start(sweep)
    member = manifest.subfolder(manifest.subfolder(sweep, "runs"), "beta=0_seed=0")
    manifest.enter(member, runlog.CONFIG)
    (member / runlog.CONFIG).write_text("{}")
    (member / runlog.PARAMS).write_bytes(b"mine")
    (sweep / "pbt_values.png").write_bytes(b"mine")
    (sweep / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="pbt_values.png, runs/beta=0_seed=0/params.msgpack, "
                                          "which gnc_brax did not write"):
        runfolder.check_resumable(sweep)
    (sweep / "pbt_values.png").unlink()
    (member / runlog.PARAMS).unlink()
    runfolder.check_resumable(sweep)  # notes.txt and our config.json: nothing it replaces


def test_a_resume_it_cannot_do_says_why_and_the_way_out(stopped, tmp_path, capsys):
    """Issue 54: a user's ``checkpoints/4/`` made --resume print absl warnings, then a line
    about an unreadable checkpoint 4; a run killed before its first checkpoint said only "no
    checkpoint", also while that run was still running."""
    run = copy(stopped, tmp_path / "run")
    (run / "checkpoints" / "4").mkdir()
    (run / "checkpoints" / "4" / "notes.txt").write_text("mine")
    refused(run, capsys, "checkpoints/4 is not a checkpoint gnc_brax wrote", "move it out")
    early = copy(stopped, tmp_path / "early")
    shutil.rmtree(early / "checkpoints")
    refused(early, capsys, "no checkpoint to resume from (the run stopped before its first",
            "--overwrite")
    from gnc_brax.records import runfolder
    with runfolder.claim(early, fresh=False):  # a live run, before its first checkpoint
        assert train.main(["--resume", str(early), "--compile_cache", ""]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "is still running (pid " in err, err


def test_a_run_folder_is_locked_for_the_life_of_its_run(stopped, tmp_path, capsys):
    from gnc_brax.records import runfolder
    run = copy(stopped, tmp_path / "run")
    before = digest(run)
    with runfolder.claim(run, fresh=False):  # another run holds it
        assert train.main(["--resume", str(run), "--compile_cache", ""]) == 2
        assert "is in use by another run (pid " in capsys.readouterr().err
        assert train.main(FLAGS + ["--out", str(run), "--overwrite"]) == 2
        assert "is in use by another run" in capsys.readouterr().err
    assert digest(run) == before
    # A lock file left by a killed process holds no lock: the next run takes it over.
    (run / runfolder.LOCK).write_text("pid 999999 on elsewhere since long ago\n")
    assert train.main(["--resume", str(run), "--compile_cache", ""]) == 0
    assert [m["epoch"] for m in runlog.read_metrics(run)] == [1, 2, 3, 4]
    assert f"pid {os.getpid()}" in (run / runfolder.LOCK).read_text()


def test_a_torn_metrics_line_is_dropped_and_damage_before_it_refused(stopped, tmp_path, capsys):
    torn = copy(stopped, tmp_path / "torn")
    with open(torn / "metrics.jsonl", "a") as f:
        f.write('{"epoch": 3, "eval_ret')  # a crash in mid-write of epoch 3's line
    assert train.main(["--resume", str(torn), "--compile_cache", ""]) == 0
    assert [m["epoch"] for m in runlog.read_metrics(torn)] == [1, 2, 3, 4]
    damaged = copy(stopped, tmp_path / "damaged")
    lines = (damaged / "metrics.jsonl").read_text().splitlines()
    (damaged / "metrics.jsonl").write_text(lines[0][:20] + "\n" + lines[1] + "\n")
    refused(damaged, capsys, "line 1 is damaged")


@pytest.mark.parametrize("field", ["env_steps", "grad_steps"])
def test_a_count_edited_upward_is_refused_on_resume(stopped, tmp_path, capsys, field):
    """Issue 54: an edited ``env_steps`` passed the strict readers; one that still rises from
    epoch to epoch passed the order check too. The checkpoint's epoch's record must count what
    the checkpoint holds."""
    edited = copy(stopped, tmp_path / "edited")
    lines = [json.loads(x) for x in (edited / "metrics.jsonl").read_text().splitlines()]
    lines[-1][field] += 16
    (edited / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    refused(edited, capsys, f"epoch 2's {field} is {lines[-1][field]}, its checkpoint's "
                            f"{lines[-1][field] - 16}", "refusing to resume")


def test_sweep_names_are_exact_and_duplicates_refused(capsys):
    from gnc_brax.axes import exact_text, expand, parse_axes
    for axis, message in (("beta=0.1,0.1", "0.1 and 0.1 are the same value"),
                          ("beta=0.1,0.1000000001", "the same value in float32")):
        with pytest.raises(ConfigError, match=message):
            parse_axes([axis], "gnc")
        assert train.main(FLAGS + ["--sweep", axis]) == 2
        assert message in capsys.readouterr().err
    # 0.1000001 had the name of 0.1 (6 digits); now every name is its value, exactly.
    names = [r.name for r in expand(parse_axes(["beta=0.1,0.1000001,1e9"], "gnc"), 1, 0, {})]
    assert names == ["beta=0.1_seed=0", "beta=0.1000001_seed=0", "beta=1e+09_seed=0"]
    for value in (0.1, 0.1000001, 1 / 3, 123456789.0, 1e-7):
        assert float(exact_text(value)) == value  # reads back as the value


def test_skip_mode_stops_when_most_updates_are_skipped(tmp_path, capsys):
    # Every update's critic loss overflows: under skip, all would be skipped and the run would
    # report success; past --max_skipped it stops like a NaN under stop.
    out = tmp_path / "skipall"
    code = train.main(FLAGS + ["--out", str(out), "--on_nonfinite", "skip", "--reward_scale",
                               "1e30"])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "updates were skipped for NaN/inf (more than --max_skipped 0.1)" in err
    assert not runlog.is_finished(out)
    # The hint names only flags a user can apply (a new run's), and --max_skipped alone is
    # refused as a flag that would change nothing.
    assert "--max_skipped" in err and "--resume" not in err.split(";")[-1]
    assert train.main(FLAGS + ["--max_skipped", "0.5"]) == 2
    assert "--max_skipped is read only with --on_nonfinite skip" in capsys.readouterr().err


def test_bad_paths_and_values_are_one_line_exit_2(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [(["--out", str(afile)], "a file, not a folder"),
             (["--out", str(afile / "sub")], "can't make the run folder there (Not a directory)"),
             (["--out", "/proc/gnc_brax_run"], "can't make the run folder there"),
             (["--seed", "1e30"], "--seed must be an integer in [0, 2^32)"),
             (["--seed", "4294967295", "--seeds", "2"], "runs past the largest seed"),
             (["--lr_critic", "1e300"], "--lr_critic 1e+300 overflows float32"),
             (["--reward_scale", "1e39"], "--reward_scale 1e+39 overflows float32"),
             (["--hidden_size", "1e9"], "lower --hidden_size"),
             (["--replay_shards", "0"], "--replay_shards must be")]
    for extra, message in cases:
        assert train.main(FLAGS + extra) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (extra, err)


def test_a_full_disk_is_one_line_and_the_previous_checkpoint_stays(stopped, tmp_path, capsys,
                                                                      monkeypatch):
    run = copy(stopped, tmp_path / "run")
    real = shutil.disk_usage

    def full(path):  # room for the first checkpoint of the resumed run, not the next
        usage = real(path)
        full.calls += 1
        return usage._replace(free=usage.free if full.calls == 1 else 1000)
    full.calls = 0
    monkeypatch.setattr(shutil, "disk_usage", full)
    assert train.main(["--resume", str(run), "--compile_cache", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no room for a checkpoint" in err and \
        "the checkpoint of epoch 3 is kept" in err, err
    assert checkpoint.latest(run) == 3


def test_a_full_disk_before_the_first_checkpoint_says_there_is_none(tmp_path, capsys,
                                                                      monkeypatch):
    """Issue 29: no earlier checkpoint, so the line may not promise one."""
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    assert train.main(FLAGS + ["--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no room for a checkpoint" in err and \
        "there is no earlier checkpoint" in err and "kept" not in err, err


def test_run_files_are_created_as_open_would(stopped):
    mask = os.umask(0)
    os.umask(mask)
    for name in ("config.json", "status.json", "metrics.jsonl"):
        assert stat.S_IMODE((stopped / name).stat().st_mode) == 0o666 & ~mask, name


def test_the_viewer_page_and_server_resist_hostile_names_and_hosts(monkeypatch):
    import http.client
    import re
    import socket
    import threading
    import time
    from gnc_brax.inspection import viewer
    hostile = "<!--<script>&</script>"
    page = viewer.viewer_page({"title": hostile}).decode()
    data = re.search(r'<script id="scene" type="application/json">(.*?)</script>', page,
                     re.S).group(1)
    assert "<" not in data and ">" not in data and "&" not in data
    assert json.loads(data)["title"] == hostile
    monkeypatch.setattr(viewer, "IDLE_S", 0.5)
    server = viewer.page_server(b"<html>ok</html>", 0)
    port = server.server_address[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        for host, status in ((f"127.0.0.1:{port}", 200), (f"localhost:{port}", 200),
                             ("attacker.example", 403)):
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            conn.request("GET", "/", headers={"Host": host})
            assert conn.getresponse().status == status, host
            conn.close()
        idle = socket.create_connection(("127.0.0.1", port), timeout=5)
        t = time.time()
        assert idle.recv(1) == b""  # the server closed the idle connection
        assert time.time() - t < 4
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("theirs", ["params.msgpack", "checkpoints/4/notes.txt"])
def test_a_file_put_in_a_run_while_it_trains_is_never_replaced(theirs, tmp_path):
    """Issue 54: a path that appears in a live run's folder before the run writes there (the
    final params, the last epoch's checkpoint) is the user's, since every path of ours is
    entered before it exists: the run stops in one line and the file is as the user left it."""
    import gnc_brax
    run, epochs = tmp_path / "run", []

    def put(step, metrics):
        epochs.append(step)
        if len(epochs) == 1:
            (run / theirs).parent.mkdir(exist_ok=True)
            (run / theirs).write_text("mine")
    with pytest.raises((ConfigError, OSError), match="appeared while the run went on and is not "
                                                     "gnc_brax's, so the run stopped") as error:
        gnc_brax.train(TINY["env"], **{k: v for k, v in TINY.items() if k != "env"},
                       out=str(run), progress_fn=put)
    assert (run / theirs).read_text() == "mine"
    assert str(run / theirs.split("/notes.txt")[0]) in str(error.value)
    assert "epoch 4 is kept" not in str(error.value)  # the user's folder is no checkpoint
    assert len(epochs) == TINY["num_evals"]  # it trained to the end, then refused
