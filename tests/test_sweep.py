"""A sweep is one vmapped program: its runs equal single runs, and new values never recompile."""
import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from gnc_brax.run import programs
from gnc_brax.records import runlog
from gnc_brax.config import ConfigError, TrainConfig, default_hyper, make_hyper
from gnc_brax.loop import make_train
from gnc_brax.records.resumed import resumed
from gnc_brax.axes import expand, parse_axes
from gnc_brax.sweeps import make_sweep_fns, plan_batch, run_sweep
from tests.test_loggers import assert_events_match_metrics

# Its module fixtures (runs, compiled trainers) are made once per xdist worker: keep it on one.
pytestmark = pytest.mark.xdist_group("test_sweep")

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(env="point_mass", algo="gnc", num_envs=16, batch_size=128, grad_updates_per_step=8,
            hidden_size=64, num_eval_envs=16, buffer_size=20000, learning_starts=400,
            normalize_obs=False, num_timesteps=400 + 2 * 3 * 16, num_evals=2)
BASE = {k: float(v) for k, v in default_hyper(TINY["algo"]).items()}


@pytest.fixture(scope="module")
def trainer():
    return make_train(TrainConfig(**TINY))


@pytest.fixture(scope="module")
def fns(trainer):
    return make_sweep_fns(trainer)


@pytest.fixture(scope="module")
def sweep(trainer, fns, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    printed = []
    with pytest.MonkeyPatch.context() as patch:  # "still compiling" lines even for this tiny run
        patch.setattr(programs, "HEARTBEAT_FIRST_S", 0.01)
        patch.setattr(programs, "HEARTBEAT_S", 0.05)
        result = run_sweep(TrainConfig(**TINY), BASE, parse_axes(["beta=0,0.2"], "gnc"), 2,
                           out, trainer=trainer, fns=fns, print_fn=printed.append)
    return out, {**result, "printed": printed}


def test_run_k_equals_the_single_run(trainer, sweep):
    """Over these 48 updates the sweep's run and the single run agree to float rounding. Over
    thousands of updates the rounding differences of batched and unbatched matrix products
    grow (Adam turns them into steps of learning-rate size), so longer runs differ by more."""
    out, _ = sweep
    init, prefill, epoch = (jax.jit(trainer.init), jax.jit(trainer.prefill),
                            jax.jit(trainer.epoch))
    state = prefill(init(jax.random.PRNGKey(1), make_hyper("gnc", {**BASE, "beta": 0.2})))
    single = []
    for _ in range(TINY["num_evals"]):
        state, m = epoch(state)
        single.append(jax.device_get(m))
    swept = runlog.read_metrics(out / "runs" / "beta=0.2_seed=1")
    for a, b in zip(single, swept):
        for key in ("eval_return", "critic_loss", "actor_loss", "q_mean"):
            np.testing.assert_allclose(float(a[key]), b[key], rtol=1e-5, atol=1e-6)
        assert int(a["env_steps"]) == b["env_steps"]


def test_the_compiling_epoch_shows_seconds_not_a_rate(sweep):
    """Issue 18: the first epoch's wall clock is mostly compiling; its line says so instead of
    printing it as throughput, and the ETA leaves it out. Issue 30: while init and prefill,
    then the epoch, compile (on their first call, not through CompileWatch), the "still
    compiling" line says so; none once it trained."""
    lines = sweep[1]["printed"]
    first = next(line for line in lines if line.startswith("[1/2]"))
    second = next(line for line in lines if line.startswith("[2/2]"))
    assert "compiled and ran in" in first and "/s in all" not in first and "left" not in first
    assert "/s in all" in second and "left ~0s" in second
    assert any(line.startswith("compiling init and prefill") for line in lines)
    at = lambda text: next(i for i, line in enumerate(lines) if line.startswith(text))
    started, trained = at("started in"), lines.index(first)
    alive = {i: line for i, line in enumerate(lines) if line.startswith("still compiling")}
    assert any(line.startswith("still compiling init and prefill (") and i < started
               for i, line in alive.items()), lines
    assert any(line.startswith("still compiling the training epoch (") and started < i < trained
               for i, line in alive.items()), lines
    assert max(alive) < trained and all("s so far: alive" in line for line in alive.values())


def test_seeds_differ_and_the_summary_holds_the_runs(sweep):
    out, result = sweep
    finals = {}
    for name in ("beta=0_seed=0", "beta=0_seed=1", "beta=0.2_seed=0", "beta=0.2_seed=1"):
        finals[name] = runlog.read_metrics(out / "runs" / name)[-1]["eval_return"]
    assert finals["beta=0_seed=0"] != finals["beta=0_seed=1"]
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["beta"]) for r in rows] == [0.0, 0.2]
    for row, beta in zip(rows, ("0", "0.2")):
        seeds = [finals[f"beta={beta}_seed={s}"] for s in (0, 1)]
        assert int(row["seeds"]) == 2
        np.testing.assert_allclose(float(row["mean"]), np.mean(seeds), rtol=1e-6)
        np.testing.assert_allclose(float(row["std"]), np.std(seeds, ddof=1), rtol=1e-6)
        half = 12.706 * np.std(seeds, ddof=1) / np.sqrt(2)
        np.testing.assert_allclose(float(row["ci95_high"]) - float(row["mean"]), half, rtol=1e-4)
    for png in ("curves.png", "return_vs_beta.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert runlog.is_finished(out)


def test_other_values_of_the_same_shape_do_not_recompile(trainer, fns, sweep, tmp_path):
    _, _, epoch = fns
    before = epoch._cache_size()
    traces = trainer.trace_counts["epoch"]
    run_sweep(TrainConfig(**TINY), BASE, parse_axes(["beta=0.07,0.3", "alpha=0.05"], "gnc"), 2,
              tmp_path / "again", trainer=trainer, fns=fns, print_fn=lambda _: None)
    assert epoch._cache_size() == before == 1
    assert trainer.trace_counts["epoch"] == traces


def test_grid_of_two_parameters():
    axes = parse_axes(["beta=0,0.1", "alpha=0.1,0.2,0.3"], "gnc")
    runs = expand(axes, 2, 5, BASE)
    assert len(runs) == 12
    assert runs[0].swept == {"beta": 0.0, "alpha": 0.1} and runs[0].seed == 5
    assert runs[-1].swept == {"beta": 0.1, "alpha": 0.3} and runs[-1].seed == 6
    assert runs[-1].hyper["lr_actor"] == BASE["lr_actor"]


@pytest.mark.parametrize("item, message, algo", [
    ("num_envs=16,32", "can't be swept, it is static", "gnc"),
    ("hidden_size=64", "can't be swept, it is static", "gnc"),
    ("nonsense=1", "unknown hyperparameter", "gnc"),
    ("beta", "write NAME=V1,V2", "gnc"),
    ("beta=0,x", "not a number", "gnc"),
    ("beta=-1", "--beta must be >= 0", "gnc"),
    ("gamma=nan", "finite", "gnc"),
    # A value the algorithm does not read: refused, naming those that do.
    ("beta=0,0.1", "--beta is not read by sac.*read by gnc, gnc-vp, gnc-pr", "sac"),
    ("expl_noise=0.1,0.3", "--expl_noise is not read by gnc.*read by td3, ddpg", "gnc"),
    ("target_noise=0.1", "--target_noise is not read by ddpg.*read by td3$", "ddpg"),
    ("alpha=0.1", "--alpha is not read by td3.*read by gnc, gnc-vp, gnc-pr, sac", "td3"),
])
def test_bad_sweeps_are_refused(item, message, algo):
    with pytest.raises(ConfigError, match=message):
        parse_axes([item], algo)


@pytest.mark.parametrize("algo", ["gnc", "gnc-vp", "gnc-pr", "sac", "td3", "ddpg"])
def test_stacked_hypers_carry_the_run_axis_in_every_field(algo):
    """The sweep vmaps the whole Hyper over its leading axis, so every field must have it,
    those the algorithm does not read too (sac: beta; ddpg: target_noise, target_noise_clip)."""
    from gnc_brax.sweeps import stack_hypers
    hyper = stack_hypers(algo, expand([], 3, 0, default_hyper(algo)))
    assert {k: v.shape for k, v in vars(hyper).items()} == {k: (3,) for k in vars(hyper)}


def test_a_sweep_axis_of_td3():
    axes = parse_axes(["expl_noise=0.1,0.3", "tau_actor=0.005,1"], "td3")
    assert axes == [("expl_noise", [0.1, 0.3]), ("tau_actor", [0.005, 1.0])]
    runs = expand(axes, 1, 0, default_hyper("td3"))
    assert len(runs) == 4 and "beta" not in runs[0].hyper and "alpha" not in runs[0].hyper


def test_memory_plan_suggests_a_batch_that_fits(monkeypatch):
    import gnc_brax.sweeps as sweep_mod
    config = TrainConfig(**{**TINY, "buffer_size": 16000})
    per_run = sweep_mod.estimate_buffer_bytes(config)
    monkeypatch.setattr(sweep_mod, "device_memory_bytes", lambda: int(per_run * 5 / 0.8))
    assert plan_batch(config, 4, None, 1) == 4
    with pytest.raises(ConfigError, match="--runs_per_batch 5 fits"):
        plan_batch(config, 25, None, 1)
    assert plan_batch(config, 25, 5, 1) == 5


@pytest.mark.slow
def test_sweep_sharded_over_four_cpu_devices(tmp_path):
    """The run axis spread over 4 (forced) host devices, through the CLI."""
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")  # the suite's own
               + " --xla_force_host_platform_device_count=4")
    out = tmp_path / "sharded"
    proc = subprocess.run(
        [sys.executable, "train.py", "--env", "point_mass", "--sweep", "beta=0,0.1",
         "--seeds", "2", "--num_timesteps", "3000", "--num_evals", "2", "--out", str(out),
         "--compile_cache", ""], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "on 4 devices" in proc.stdout
    members = [d for d in (out / "runs").iterdir() if d.is_dir()]
    assert len(members) == 4
    finals = [runlog.read_metrics(d)[-1]["eval_return"] for d in members]
    assert all(np.isfinite(finals)) and len(set(finals)) == 4


def test_a_stopped_sweep_resumes_as_a_whole(trainer, fns, tmp_path):
    """Two batches of two runs; stopped after 3 sweep epochs (inside the second batch)."""
    from gnc_brax.run.runner import Interrupted
    axes = parse_axes(["beta=0,0.2"], "gnc")
    whole = tmp_path / "whole"
    run_sweep(TrainConfig(**TINY), BASE, axes, 2, whole, runs_per_batch=2, trainer=trainer,
              fns=fns, print_fn=lambda _: None)
    split = tmp_path / "split"
    with pytest.raises(Interrupted):
        run_sweep(TrainConfig(**TINY), BASE, axes, 2, split, runs_per_batch=2, trainer=trainer,
                  fns=fns, print_fn=lambda _: None, stop_after_epochs=3)
    run_sweep(TrainConfig(**TINY), BASE, axes, 2, split, runs_per_batch=2, trainer=trainer,
              fns=fns, print_fn=lambda _: None, resume=resumed(split).info)
    timing = {"wall_s", "epoch_s", "sps", "compute_sps"}
    for run in (p for p in (whole / "runs").iterdir() if p.is_dir()):
        a = runlog.read_metrics(run)
        b = runlog.read_metrics(split / "runs" / run.name)
        assert [m["epoch"] for m in b] == [1, 2]
        assert [{k: v for k, v in m.items() if k not in timing} for m in a] == \
               [{k: v for k, v in m.items() if k not in timing} for m in b]
        assert (run / "params.msgpack").read_bytes() == \
               (split / "runs" / run.name / "params.msgpack").read_bytes()
        assert_events_match_metrics(split / "runs" / run.name)
    assert runlog.is_finished(split)
    # tensorboard --logdir SPLIT overlays the members: one TensorBoard run each.
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
    shown = EventMultiplexer().AddRunsFromDirectory(str(split))
    shown.Reload()
    assert sorted(shown.Runs()) == sorted(f"runs/{r.name}" for r in (whole / "runs").iterdir() if r.is_dir())


def test_a_diverged_member_is_reported_counted_and_exits_3(trainer, fns, sweep, tmp_path,
                                                           monkeypatch, capsys):
    """lr_critic 1e9 turns the critic loss to inf within a few updates; through train.py's
    command line (the module's compiled program serves it: same config, same 4-run shape)."""
    import train
    import gnc_brax.sweeps as sweep_mod
    real = sweep_mod.run_sweep
    monkeypatch.setattr(sweep_mod, "run_sweep",
                        lambda *a, **k: real(*a, trainer=trainer, fns=fns, **k))
    flags = [x for k, v in TINY.items() for x in (f"--{k}", str(v))]
    out = tmp_path / "div"
    code = train.main(flags + ["--sweep", "beta=0.2", "--sweep", "lr_critic=3e-4,1e9",
                               "--seeds", "2", "--out", str(out), "--compile_cache", ""])
    printed = capsys.readouterr()
    assert code == 3
    assert printed.err.count("\n") == 1 and "2 runs diverged" in printed.err
    assert all(f"beta=0.2_lr_critic=1e+09_seed={s}" in printed.err for s in (0, 1))
    assert "sweep of gnc on point_mass finished: 4 runs, 2 diverged" in printed.out
    for seed in (0, 1):
        bad = out / "runs" / f"beta=0.2_lr_critic=1e+09_seed={seed}"
        status = runlog.read_status(bad)
        assert status["status"] == "diverged" and not status["finished"]
        assert status["env_step"] > 400 and "critic" in status["quantity"]
        lines = runlog.read_metrics(bad)
        assert lines[-1]["diverged"] and len(lines) == status["epoch"]  # nothing after it
        assert np.isfinite(lines[-1]["eval_return"])  # its last finite parameters, evaluated
        # The healthy members finish as in a sweep without the diverging ones.
        good = out / "runs" / f"beta=0.2_lr_critic=0.0003_seed={seed}"
        assert runlog.read_status(good)["status"] == "finished"
        ref = runlog.read_metrics(sweep[0] / "runs" / f"beta=0.2_seed={seed}")
        for a, b in zip(runlog.read_metrics(good), ref):
            for key in ("eval_return", "critic_loss", "actor_loss"):
                np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-6)
    with open(out / "summary.csv") as f:
        rows = {float(r["lr_critic"]): r for r in csv.DictReader(f)}
    assert int(rows[1e9]["diverged"]) == 2 and int(rows[1e9]["seeds"]) == 2
    assert int(rows[3e-4]["diverged"]) == 0
    scores = [runlog.read_metrics(out / "runs" / f"beta=0.2_lr_critic=1e+09_seed={s}")[-1]
              ["eval_return"] for s in (0, 1)]
    np.testing.assert_allclose(float(rows[1e9]["mean"]), np.mean(scores), rtol=1e-6)
    assert runlog.read_status(out)["diverged"] == 2
    assert (out / "curves.png").stat().st_size > 5000


def test_statistics_count_every_seed():
    from gnc_brax import stats
    s = stats.mean_ci([80.0, 90.0, float("nan")])
    assert s["n"] == 3 and s["nonfinite"] == 1 and np.isnan(s["mean"]) and np.isnan(s["ci95"])
    assert stats.mean_ci([80.0, 90.0, None])["nonfinite"] == 1
    s = stats.mean_ci([80.0, 90.0, 10.0])
    assert s["n"] == 3 and s["mean"] == pytest.approx(60.0)
    # A diverged run's metrics stop at its divergence: its score is that last evaluation, and
    # its curve stays there.
    lines = [{"eval_return": 5.0}, {"eval_return": 7.0, "diverged": True}]
    assert stats.run_score(lines) == 7.0
    assert stats.padded_curve(lines, 4) == [5.0, 7.0, 7.0, 7.0]


def test_a_sweep_with_a_diverged_member_resumes_as_a_whole(trainer, fns, tmp_path):
    from gnc_brax.run.runner import Interrupted
    axes = parse_axes(["lr_critic=3e-4,1e9"], "gnc")
    quiet = dict(trainer=trainer, fns=fns, print_fn=lambda _: None)
    whole = run_sweep(TrainConfig(**TINY), BASE, axes, 2, tmp_path / "whole", **quiet)
    with pytest.raises(Interrupted):
        run_sweep(TrainConfig(**TINY), BASE, axes, 2, tmp_path / "split", stop_after_epochs=1,
                  **quiet)
    split = run_sweep(TrainConfig(**TINY), BASE, axes, 2, tmp_path / "split",
                      resume=resumed(tmp_path / "split").info, **quiet)
    assert whole["diverged"] == split["diverged"] == ["lr_critic=1e+09_seed=0",
                                                      "lr_critic=1e+09_seed=1"]
    timing = {"wall_s", "epoch_s", "sps", "compute_sps"}
    for run in (p for p in (tmp_path / "whole" / "runs").iterdir() if p.is_dir()):
        other = tmp_path / "split" / "runs" / run.name
        assert runlog.read_status(run) == runlog.read_status(other)
        assert [{k: v for k, v in m.items() if k not in timing} for m in runlog.read_metrics(run)] \
            == [{k: v for k, v in m.items() if k not in timing} for m in runlog.read_metrics(other)]


@pytest.fixture(scope="module")
def stopped_sweep(trainer, fns, tmp_path_factory):
    """Two batches of two runs, stopped after 3 sweep epochs (batch 1 finished, batch 2 at its
    epoch 1 of 2)."""
    from gnc_brax.run.runner import Interrupted
    out = tmp_path_factory.mktemp("stopped_sweep") / "sweep"
    with pytest.raises(Interrupted):
        run_sweep(TrainConfig(**TINY), BASE, parse_axes(["beta=0,0.2"], "gnc"), 2, out,
                  runs_per_batch=2, trainer=trainer, fns=fns, print_fn=lambda _: None,
                  stop_after_epochs=3)
    return out


def _edit_config(member):
    info = runlog.read_config(member)
    info["config"]["algo"], info["hyper"]["beta"] = "gnc-vp", 0.1
    runlog.write_json(member / "config.json", info)


def _reorder(member):
    lines = (member / "metrics.jsonl").read_text().splitlines()
    (member / "metrics.jsonl").write_text("\n".join(lines[::-1] + lines) + "\n")


@pytest.mark.parametrize("member, damage, says", [
    ("beta=0_seed=0", lambda m: (m / "metrics.jsonl").unlink(), "holds epochs [], not 1 to 2"),
    ("beta=0.2_seed=1", lambda m: (m / "metrics.jsonl").unlink(), "holds epochs [], not 1 to 1"),
    ("beta=0_seed=1", _edit_config, "config.json's config is not this member's"),
    ("beta=0_seed=0", _reorder, "not 1 to 2 in order"),
    ("beta=0.2_seed=0", lambda m: shutil.rmtree(m), "is missing"),
    ("beta=0_seed=1", lambda m: (m / "checkpoints").mkdir(), "holds checkpoints/"),
    ("beta=0_seed=0", lambda m: (m / "params.msgpack").unlink(), "has no params.msgpack"),
])
def test_a_resume_checks_every_member_as_a_single_run_is_checked(stopped_sweep, tmp_path,
                                                                   capsys, member, damage, says):
    """Issue 29: a member deleted, edited, reordered or written into by another run is refused
    in one line, exit 2, nothing changed."""
    import train
    from tests.test_run_safety import digest
    root = tmp_path / "sweep"
    shutil.copytree(stopped_sweep, root)
    damage(root / "runs" / member)
    before = digest(root)
    assert train.main(["--resume", str(root), "--compile_cache", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"member {member}" in err and says in err, err
    assert digest(root) == before


def test_a_sweeps_folder_resumes_by_its_own_request_and_nothing_else(stopped_sweep, tmp_path,
                                                                     capsys):
    """Issue 53 part 3: ``records.resumed`` reads a folder's config.json once into what continuing
    it needs (its kind, axes, seeds, batches), for every entry point; a sweep's budget is not
    raised and a single run's resume is refused for it, in one line, nothing changed."""
    import gnc_brax
    import train
    from gnc_brax.records.resumed import resumed
    from tests.test_run_safety import digest
    root = tmp_path / "sweep"
    shutil.copytree(stopped_sweep, root)
    r = resumed(root)
    assert (r.kind, r.axes, r.seeds, r.runs_per_batch, r.pbt_every) == (
        "sweep", [("beta", [0.0, 0.2])], 2, 2, None)
    assert r.config == TrainConfig(**{**TINY, "impl": "jax",  # auto, resolved and recorded
                                      "steps_per_epoch": r.config.steps_per_epoch})
    before = digest(root)
    assert train.main(["--resume", str(root), "--num_timesteps", "100000",
                       "--compile_cache", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a sweep's budget can't be raised" in err, err
    with pytest.raises(ConfigError, match="a folder of a sweep, not of one online run"):
        gnc_brax.train("point_mass", resume=str(root))
    assert digest(root) == before


def test_no_single_run_writes_into_a_sweep(stopped_sweep, tmp_path, capsys):
    """Into a member's folder, idle or not, and under a folder another run holds: refused
    before anything is written."""
    import train
    from gnc_brax.records import runfolder
    from tests.test_run_safety import digest
    root = tmp_path / "sweep"
    shutil.copytree(stopped_sweep, root)
    before = digest(root)
    flags = [f"--{k}={v}" for k, v in TINY.items()] + ["--compile_cache", ""]
    member = root / "runs" / "beta=0_seed=0"
    assert train.main(flags + ["--out", str(member), "--overwrite"]) == 2
    assert f"is a member of the runs in {root}" in capsys.readouterr().err
    # The sweep, running in another process (it holds the root's lock).
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR); "
        "fcntl.flock(fd, fcntl.LOCK_EX); print('held', flush=True); time.sleep(120)"),
        str(root / runfolder.LOCK)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert train.main(flags + ["--out", str(root / "notes" / "run")]) == 2
        assert f"is inside {root}, which is in use by another run" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert digest(root) == before
