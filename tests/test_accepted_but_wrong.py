"""Input that used to be accepted and then did the wrong thing (issue 40, part 3), each refused
before anything compiles or done as asked:

* a fresh run anywhere inside a sweep's folder (only a direct child of ``runs/`` was checked);
* ``--seeds`` and ``--runs_per_batch`` beside ``--resume`` (silently ignored);
* ``--checkpoint_interval 0``: it started, and its run could never be resumed; the flag and
  the resume's check of config.json now share one rule (0 is refused; a checkpoint after every
  evaluation is ``--checkpoint_every 1``);
* from Python: ``sweep(seeds=0)`` (one seed), a callback that is not callable (found after a
  compile and an epoch), ``load_policy(environment=...)`` of another env (ignored),
  ``train(overwrite=True)`` (refused as ``unrecognized arguments: true``), flags of train.py
  that no keyword stands for, a run's own settings beside ``resume``, the checkpoint and
  logger keywords (parsed, then ignored).

Most refusals come before a run starts; the ``no_start`` fixture makes starting one an error,
so those tests compile nothing, on today's code or on the code they were written against.
"""
import dataclasses
import json

import pytest

import gnc_brax
from gnc_brax.config import ConfigError, TrainConfig, default_hyper
from gnc_brax.records import checkpoint, runfolder, runlog
from tests.test_api import TINY, Drift

CLI_TINY = ["--env", "point_mass", "--num_envs", "4", "--num_timesteps", "96", "--num_evals", "2",
            "--batch_size", "16", "--grad_updates_per_step", "2", "--learning_starts", "16",
            "--hidden_size", "16", "--critic_layers", "1", "--policy_layers", "1",
            "--num_eval_envs", "2", "--episode_length", "10", "--buffer_size", "64",
            "--compile_cache", ""]


def write_run(path, env="point_mass", **extra):
    """A run folder's config.json as our runs write it (nothing trained; its manifest too):
    enough for every check that reads a folder before a run starts."""
    from gnc_brax.records import manifest, runlog
    if manifest.kept(path.parent):  # a sweep's member: its runs/ entered as our runs do
        manifest.enter(path.parent, path.name, "folder")  # (before it exists, as ours are)
    path.mkdir(parents=True)
    manifest.start(path)
    info = {"config": dataclasses.asdict(TrainConfig(env=env)), "hyper": default_hyper("gnc"),
            **extra}
    runlog.write_json(path / "config.json", info)
    return path


def write_sweep(root):
    """A sweep's root and its one member, as host_loop.drive writes them."""
    write_run(root, sweep={"axes": [{"name": "beta", "values": [0.0]}], "seeds": 1,
                           "runs": ["beta=0_seed=0"], "runs_per_batch": 1, "devices": 1})
    from gnc_brax.records import manifest
    manifest.subfolder(root, "runs")
    write_run(root / "runs" / "beta=0_seed=0",
              sweep_run={"swept": {"beta": 0.0}, "seed": 0})
    return root


@pytest.fixture
def no_start(monkeypatch):
    """Starting a run (building its trainer, or the run itself) is a test failure."""
    from gnc_brax import loop, sweeps
    from gnc_brax.run import runner

    def started(*args, **kwargs):
        raise AssertionError("a run started: the input was not refused before it")
    for module, name in ((runner, "train_run"), (sweeps, "run_sweep"), (loop, "make_train")):
        monkeypatch.setattr(module, name, started)


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


# --- a fresh run inside a sweep's folder --------------------------------------------------

@pytest.mark.parametrize("where, names", [
    ("runs/beta=0_seed=0/x", "the sweep in"),  # inside a member
    ("runs/beta=0_seed=0/x/y", "the sweep in"),  # deeper
    ("notes/run", "the sweep in"),  # beside runs/, under the sweep's root
])
def test_a_fresh_run_anywhere_inside_a_sweep_is_refused(tmp_path, capsys, where, names):
    import train
    root = write_sweep(tmp_path / "sweep")
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    assert train.main(CLI_TINY + ["--out", str(root / where)]) == 2
    err = one_line(capsys)
    assert f"is inside {names} {root.resolve()}" in err, err
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before  # nothing written


def test_a_fresh_run_inside_a_lone_sweep_member_or_beside_a_sweep(tmp_path):
    """A member's folder copied out of its sweep is still a member's; a folder beside a sweep
    is free (the check reads config.json, not names)."""
    member = write_run(tmp_path / "copied", sweep_run={"swept": {"beta": 0.0}, "seed": 0})
    with pytest.raises(ConfigError, match=f"is inside the sweep member in {member}"):
        with runfolder.claim(member / "x", fresh=True):
            pass
    assert not (member / "x").exists()
    write_sweep(tmp_path / "sweep")
    with runfolder.claim(tmp_path / "beside", fresh=True) as out:
        assert out.is_dir()


# --- --seeds and --runs_per_batch on --resume ------------------------------------------------

def test_resume_refuses_seeds_and_runs_per_batch(tmp_path, capsys):
    """A run's and a sweep's folder alike: refused as every other flag is on a resume, even
    at its default value (it would be ignored)."""
    import train
    run = write_run(tmp_path / "run")
    sweep = write_sweep(tmp_path / "sweep")
    for folder in (run, sweep):
        for flags, says in ((["--seeds", "3"], "--seeds would change it"),
                            (["--seeds", "1"], "--seeds would change it"),
                            (["--runs_per_batch", "2"], "--runs_per_batch would change it")):
            assert train.main(["--resume", str(folder)] + flags) == 2, (folder, flags)
            err = one_line(capsys)
            assert says in err, (folder, flags, err)


# --- --checkpoint_interval 0 ---------------------------------------------------------------

def test_the_flag_and_the_resume_check_agree_on_checkpoint_interval():
    """Every value the flag takes, the resume's check of config.json takes, and the other way
    round; what a run records reads back as the same schedule."""
    from gnc_brax.cli import checkpoint_schedule, parse
    disagree = []
    for text in ("0", "-0", "-1", "1e-9", "0.5", "600", "inf", "nan"):
        try:
            recorded = checkpoint_schedule(parse(
                CLI_TINY + ["--checkpoint_interval", text])[0]).as_dict()
        except ConfigError:
            recorded = None
        try:
            checkpoint.Schedule.checked(interval_s=float(text))
            resumes = True
        except ValueError:
            resumes = False
        if (recorded is not None) != resumes:
            disagree.append(text)
        elif recorded is not None:
            read = checkpoint.Schedule.checked(**json.loads(json.dumps(recorded)))
            assert read.as_dict() == recorded, text
    assert not disagree, f"started but can't resume, or the other way: {disagree}"


def test_a_run_with_checkpoint_interval_0_starts_only_if_it_resumes(tmp_path, capsys):
    """The edge value either is refused up front (one line, exit 2, nothing written), or the
    run it starts resumes. Today's rule: refused, pointing at --checkpoint_every 1."""
    import train
    out = tmp_path / "run"
    code = train.main(CLI_TINY + ["--checkpoint_interval", "0", "--out", str(out)])
    if code == 0:  # it started: then its resume (a raised budget, one more epoch) must run
        capsys.readouterr()
        resumed = train.main(["--resume", str(out), "--num_timesteps", "136",
                              "--compile_cache", ""])
        assert resumed == 0, f"the run started but can't resume: {capsys.readouterr().err}"
    else:
        assert code == 2
        err = one_line(capsys)
        assert "--checkpoint_interval must be a number of seconds > 0, got 0" in err, err
        assert "--checkpoint_every 1" in err, err
        assert not out.exists()


def test_checkpoint_interval_0_from_python_is_refused_before_it_starts(no_start):
    with pytest.raises(ValueError, match="checkpoint_interval must be a number of seconds > 0"):
        gnc_brax.train(Drift(), checkpoint_interval=0, **TINY)
    with pytest.raises(ValueError, match="checkpoint_interval must be a number of seconds > 0"):
        gnc_brax.sweep(Drift(), beta=[0.0, 0.1], checkpoint_interval=0, **TINY)


# --- from Python ----------------------------------------------------------------------------

def test_sweep_seeds_is_checked_as_a_keyword(no_start):
    """seeds=0 trained one seed (``seeds or 1``); each bad value names the keyword."""
    for bad in (0, -2, True, 1.5):
        with pytest.raises(ValueError, match=r"^seeds must be a positive integer"):
            gnc_brax.sweep(Drift(), seeds=bad, beta=[0.0, 0.1], **TINY)


def test_callbacks_are_checked_before_anything_compiles(no_start):
    for call, kwargs in ((gnc_brax.train, dict(progress_fn=5)),
                         (gnc_brax.train, dict(print_fn="log.txt")),
                         (gnc_brax.sweep, dict(print_fn=5, beta=[0.0, 0.1]))):
        name = next(iter(kwargs))
        with pytest.raises(TypeError, match=f"^{name}: .* is not callable") as caught:
            call(Drift(), **{**TINY, **kwargs})
        assert isinstance(caught.value, ValueError)  # bad input, as every other refusal


def test_load_policy_refuses_the_env_of_another_run(tmp_path):
    """A point_mass run read back as hopper (or as an env object) was read as point_mass; the
    name is checked, before anything is restored."""
    run = write_run(tmp_path / "run", env="point_mass")
    with pytest.raises(ValueError, match=r"^environment 'hopper': the run in .* trained "
                                         r"point_mass"):
        gnc_brax.load_policy(run, environment="hopper")
    with pytest.raises(ValueError, match=r"^environment 'python:.*Drift': the run in .* "
                                         r"trained point_mass"):
        gnc_brax.load_policy(run, environment=Drift())
    with pytest.raises(ValueError) as caught:  # its own env passes the check (nothing trained)
        gnc_brax.load_policy(run, environment="point_mass")
    assert "environment" not in str(caught.value)


def test_train_flags_that_no_keyword_stands_for_are_refused(no_start):
    """Each would be parsed and then ignored (or, for list_envs=True, refused as
    'unrecognized arguments: true'); a Brax name beside ours would lose to it."""
    cases = [(gnc_brax.train, dict(eval="runs/x"), "eval is not an argument of gnc_brax.train"),
             (gnc_brax.train, dict(offline="d.hdf5"), "offline is not an argument"),
             (gnc_brax.train, dict(list_envs=True), "list_envs is not an argument"),
             (gnc_brax.train, dict(compile_cache=""), "compile_cache is not an argument"),
             (gnc_brax.train, dict(coordinator="host:1234"), "coordinator is not an argument"),
             (gnc_brax.train, dict(env="hopper"), "env is not an argument"),
             (gnc_brax.train, dict(seeds=1), "seeds is not an argument of gnc_brax.train"),
             (gnc_brax.train, dict(sweep="beta=0,0.1"), "sweep is not an argument"),
             (gnc_brax.train, dict(learning_rate=1e-3, lr_actor=3e-4),
              "learning_rate and lr_actor both set lr_actor"),
             (gnc_brax.sweep, dict(compile_cache="", beta=[0.0, 0.1]),
              "compile_cache is not an argument of gnc_brax.sweep"),
             (gnc_brax.sweep, dict(env="hopper", beta=[0.0, 0.1]), "env is not an argument")]
    for call, kwargs, says in cases:
        with pytest.raises(ConfigError, match=says):
            call(Drift(), **{**TINY, **kwargs})


def test_a_resume_from_python_refuses_the_runs_own_settings(tmp_path, no_start):
    """They were dropped in silence (the run resumed with its own)."""
    run = write_run(tmp_path / "run")
    for kwargs, says in ((dict(beta=0.3), "drop beta"),
                         (dict(num_envs=8, tau=0.1), "drop num_envs, tau"),
                         (dict(out=str(tmp_path / "elsewhere")), "drop out"),
                         (dict(overwrite=True), "drop overwrite"),
                         (dict(checkpoint_interval=60), "drop checkpoint_interval")):
        with pytest.raises(ConfigError, match=f"resume continues the run .*; {says}$"):
            gnc_brax.train("point_mass", resume=str(run), print_fn=None, **kwargs)
    sweep = write_sweep(tmp_path / "sweep")
    with pytest.raises(ConfigError, match="drop overwrite"):
        gnc_brax.sweep("point_mass", resume=str(sweep), overwrite=True, print_fn=None)


def test_overwrite_true_replaces_a_run_and_the_schedule_keywords_are_kept(tmp_path):
    """overwrite=True replaces a finished run (it was refused as 'unrecognized arguments:
    true'), and the refusal without it says overwrite=True, not the flag; checkpoint_every,
    keep_checkpoints and logger reach the run (they were parsed and then dropped)."""
    out = write_run(tmp_path / "run", env=f"python:{Drift.__module__}.Drift")
    runlog.write_json(out / "status.json", {"finished": True})
    runlog.atomic_write(out / "metrics.jsonl", b"")
    kwargs = dict(out=str(out), checkpoint_every=1, keep_checkpoints=1, logger="none", **TINY)
    _, _, metrics = gnc_brax.train(Drift(), overwrite=True, **kwargs)
    assert metrics["epoch"] == 2
    info = json.loads((out / "config.json").read_text())
    assert info["config"]["num_envs"] == TINY["num_envs"]  # the new run's
    assert info["run"]["checkpoint"] == {"every": 1, "interval_s": 600.0, "keep": 1}
    assert info["run"]["loggers"] == []
    assert [p.name for p in (out / "checkpoints").iterdir() if p.is_dir()] == ["2"]  # keep 1
    assert not list(out.glob("events.out.tfevents.*"))
    with pytest.raises(ValueError, match="already holds a finished run; pass overwrite=True "
                                         "to replace it$"):
        gnc_brax.train(Drift(), **kwargs)


# --- flags that change nothing, and messages in the user's words (issue 54) ----------------

def test_flags_that_change_nothing_are_refused(no_start, capsys):
    """``--list_envs`` beside training flags, ``--runs_per_batch`` above the sweep's runs and
    ``--pbt`` with one evaluation: each one line, before anything starts."""
    import train
    assert train.main(["--list_envs", "--num_envs", "4"]) == 2
    assert "--list_envs lists the envs and trains nothing; --num_envs" in one_line(capsys)
    assert train.main(["--list_envs"]) == 0 and "point_mass" in capsys.readouterr().out
    assert train.main(CLI_TINY + ["--seeds", "2", "--runs_per_batch", "3"]) == 2
    assert "--runs_per_batch 3 is more than the sweep's 2 runs" in one_line(capsys)
    assert train.main(CLI_TINY + ["--sweep", "beta=0,0.1", "--seeds", "2", "--pbt",
                                  "--num_evals", "1"]) == 2
    err = one_line(capsys)
    assert "raise --num_evals" in err and "fewer than 1" not in err, err


def test_resume_with_its_own_budget_is_refused(tmp_path, no_start, capsys):
    """``--resume RUN --num_timesteps N`` where N makes the run's own epochs changes nothing,
    as ``--beta`` at its own value would: refused, as every other flag beside --resume."""
    import train
    from gnc_brax.records import checkpoint as ckpt
    run = write_run(tmp_path / "run", run={"checkpoint": ckpt.Schedule().as_dict()})
    (run / "checkpoints" / "1").mkdir(parents=True)  # a step folder: "has a checkpoint"
    own = runlog.read_config(run)["config"]["num_timesteps"]
    for n in (own, own + 1):
        assert train.main(["--resume", str(run), "--num_timesteps", str(n)]) == 2
        assert f"--num_timesteps {n} changes nothing" in one_line(capsys)


def test_eval_of_a_sweep_folder_names_its_runs(tmp_path, capsys):
    import train
    root = write_sweep(tmp_path / "sweep")
    assert train.main(["--eval", str(root), "--compile_cache", ""]) == 2
    err = one_line(capsys)
    assert "is a sweep's folder of 1 runs; pass one of them" in err and \
        "runs/beta=0_seed=0" in err, err
