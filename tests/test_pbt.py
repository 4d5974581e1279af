"""Population-based training (``gnc_brax.pbt``): the exploit step against a reference written
by hand from issue 43's rules, its records, its resume, its divergence handling, its refusals;
the slow stage runs the learning test on Drift."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train
from gnc_brax import pbt, pbt_report
from gnc_brax.agents.base import DISCOUNT, NON_NEGATIVE, POSITIVE, UNIT
from gnc_brax.config import TrainConfig, default_hyper, make_hyper
from gnc_brax.records.resumed import resumed
from gnc_brax.loop import make_train
from gnc_brax.records import runlog
from gnc_brax.axes import parse_axes
from gnc_brax.sweeps import make_sweep_fns, run_sweep

pytestmark = pytest.mark.xdist_group("test_pbt")

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(env="point_mass", algo="gnc", num_envs=8, batch_size=32, grad_updates_per_step=2,
            hidden_size=16, num_eval_envs=4, buffer_size=2000, learning_starts=64,
            normalize_obs=True, num_timesteps=64 + 4 * 4 * 8, num_evals=4)
BASE = {k: float(v) for k, v in default_hyper("gnc").items()}
TIMING = {"wall_s", "epoch_s", "sps", "compute_sps", "checkpoint_s"}
PLAN = pbt.Plan(every=1, names=("beta",), ranges=(NON_NEGATIVE,), seed=0)


@pytest.fixture(scope="module")
def trainer():
    return make_train(TrainConfig(**TINY))


@pytest.fixture(scope="module")
def fns(trainer):
    return make_sweep_fns(trainer)


def distinct_state(fns, n=4):
    """A population's state whose every leaf differs from member to member (+ the member's
    index), so that a field left out of the copy shows. (The sweep's own compiled init, of the
    4-member population below: no compile of its own.)"""
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(n)])
    hyper = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[
        make_hyper("gnc", {**BASE, "beta": 0.01 * (i + 1), "tau": 0.5}) for i in range(n)])
    state = fns[0](keys, hyper)

    def shift(x):
        i = jnp.arange(n).reshape((n,) + (1,) * (x.ndim - 1))
        return x + i.astype(x.dtype) if x.dtype != jnp.uint32 else x ^ i.astype(x.dtype)
    return state.replace(**{f: jax.tree_util.tree_map(shift, getattr(state, f))
                            for f in ("agent", "normalizer", "replay", "env_state", "key",
                                      "env_steps", "nonfinite_step", "nonfinite_what")})


# --- the exploit against the hand-written reference ------------------------------------------
# 8 members: scores and seeds chosen so that the order is known by hand, with one tie broken by
# the seed: ranked best first, 7 (60), 3 (50, seed 0), 1 (50, seed 1), 5, 2, 4, 0 (10), 6 (5).
SCORES = [10.0, 50.0, 30.0, 50.0, 20.0, 40.0, 5.0, 60.0]
SEEDS = [0, 1, 0, 0, 0, 1, 1, 1]
TOP, BOTTOM = {7, 3}, {0, 6}  # the quarters: 2 of 8


def test_the_ranking_is_best_first_with_ties_broken_by_seed():
    assert pbt.ranking(SCORES, SEEDS, [True] * 8) == [7, 3, 1, 5, 2, 4, 0, 6]
    # A diverged member, and a non-finite evaluation, rank last (in member order).
    healthy = [True] * 8
    healthy[7] = False
    scores = list(SCORES)
    scores[3] = float("nan")
    assert pbt.ranking(scores, SEEDS, healthy) == [1, 5, 2, 4, 0, 6, 3, 7]


def test_the_bottom_quarter_copies_the_top_quarter_and_moves_its_values():
    values = {"beta": np.array([0.01 * (i + 1) for i in range(8)], np.float32)}
    source, new, recipients = pbt.choose(PLAN, 1, SCORES, SEEDS, [True] * 8, values)
    assert sorted(recipients) == sorted(BOTTOM)
    for i in range(8):
        if i in BOTTOM:
            d = int(source[i])
            assert d in TOP
            moved = [np.float32(float(values["beta"][d]) * f) for f in (0.8, 1.25)]
            assert np.float32(new["beta"][i]) in moved
        else:
            assert source[i] == i and new["beta"][i] == values["beta"][i]


def test_a_diverged_member_is_replaced_and_never_a_donor():
    values = {"beta": np.full(8, 0.05, np.float32)}
    healthy = [True] * 8
    healthy[7] = healthy[2] = False  # the best score, and one from the middle
    source, _, recipients = pbt.choose(PLAN, 1, SCORES, SEEDS, healthy, values)
    assert {2, 7} <= set(recipients)
    assert all(healthy[int(source[i])] for i in recipients)
    # Nothing healthy: nothing to copy.
    source, _, recipients = pbt.choose(PLAN, 1, SCORES, SEEDS, [False] * 8, values)
    assert recipients == [] and list(source) == list(range(8))


def test_the_draws_come_from_the_seed_and_the_exploit_index_alone():
    values = {"beta": np.array([0.01 * (i + 1) for i in range(8)], np.float32)}
    draw = lambda seed, index: pbt.choose(pbt.Plan(1, ("beta",), (NON_NEGATIVE,), seed), index,
                                          SCORES, SEEDS, [True] * 8, values)
    a, b = draw(3, 2), draw(3, 2)
    assert (a[0] == b[0]).all() and (a[1]["beta"] == b[1]["beta"]).all()
    outcome = lambda seed, index: (tuple(draw(seed, index)[0]),
                                   tuple(draw(seed, index)[1]["beta"]))
    by_index = {outcome(3, k) for k in range(1, 13)}
    by_seed = {outcome(s, 2) for s in range(12)}
    assert len(by_index) > 2 and len(by_seed) > 2  # 16 outcomes each: 12 draws never agree


def test_a_moved_value_is_clipped_to_its_flag_s_range():
    assert UNIT.clip(0.9 * 1.25) == 1.0
    assert DISCOUNT.clip(0.99 * 1.25) == float(np.nextafter(np.float32(1), np.float32(0)))
    assert POSITIVE.clip(0.0) > 0 and NON_NEGATIVE.clip(-1.0) == 0.0
    assert UNIT.clip(0.5) == 0.5
    plan = pbt.Plan(1, ("tau",), (UNIT,), 0)
    _, new, recipients = pbt.choose(plan, 1, SCORES, SEEDS, [True] * 8,
                                    {"tau": np.full(8, 0.9, np.float32)})
    lowered = np.float32(float(np.float32(0.9)) * 0.8)
    assert all(new["tau"][i] in (lowered, np.float32(1.0)) for i in recipients)


def test_the_exploit_copies_every_learned_field_and_changes_nothing_else(fns):
    from gnc_brax import loop
    assert pbt.LEARNED == loop.LEARNED  # what a diverged run's freeze keeps is what is copied
    state = distinct_state(fns)
    before = jax.device_get(state)
    source = np.array([3, 1, 2, 1], np.int32)  # 0 and 3 take 3's and 1's state
    moved = np.array(before.hyper.beta)
    moved[0], moved[3] = 0.123, 0.456
    after = jax.device_get(pbt.exploit(state, source, {"beta": moved}))
    for field in ("agent", "normalizer"):  # networks, targets, optimizer states, statistics
        for a, b in zip(jax.tree_util.tree_leaves(getattr(after, field)),
                        jax.tree_util.tree_leaves(getattr(before, field))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[source])
    for field in ("nonfinite_step", "nonfinite_what"):
        np.testing.assert_array_equal(getattr(after, field), getattr(before, field)[source])
    for field in ("replay", "env_state", "key", "env_steps", "grad_steps", "epochs",
                  "nonfinite_updates", "seed_key"):  # the member's own
        for a, b in zip(jax.tree_util.tree_leaves(getattr(after, field)),
                        jax.tree_util.tree_leaves(getattr(before, field))):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(after.hyper.beta, moved)
    np.testing.assert_array_equal(after.hyper.tau, before.hyper.tau)  # not explored


def test_the_lineage_follows_each_copy_back():
    """Hand-made records: c copied from b at epoch 2, b from a at epoch 1; the best is c."""
    rec = lambda e, beta, **kw: {"epoch": e, "pbt_beta": beta, **kw}
    records = {
        "a": [rec(1, 0.1), rec(2, 0.1), rec(3, 0.1), rec(4, 0.1)],
        "b": [rec(1, 0.2, pbt_copied_from="a"), rec(2, 0.08), rec(3, 0.08), rec(4, 0.08)],
        "c": [rec(1, 0.3), rec(2, 0.3, pbt_copied_from="b"), rec(3, 0.1), rec(4, 0.1)],
    }
    segments = pbt_report.lineage(records, "c")
    assert segments == [{"first_epoch": 1, "last_epoch": 1, "member": "a"},
                        {"first_epoch": 2, "last_epoch": 2, "member": "b"},
                        {"first_epoch": 3, "last_epoch": 4, "member": "c"}]
    assert pbt_report.schedule(records, segments, ["beta"]) == {"beta": [0.1, 0.08, 0.1, 0.1]}


# --- through the sweep: records, summary, resume, divergence --------------------------------
def pbt_sweep(trainer, fns, out, **kwargs):
    return run_sweep(TrainConfig(**TINY), BASE, parse_axes(["beta=0.02,0.05,0.1,0.2"], "gnc"),
                     1, out, trainer=trainer, fns=fns, print_fn=kwargs.pop("print_fn",
                                                                           lambda _: None),
                     pbt_every=1, **kwargs)


@pytest.fixture(scope="module")
def whole(trainer, fns, tmp_path_factory):
    out = tmp_path_factory.mktemp("pbt") / "whole"
    printed = []
    compiled = pbt.exploit._cache_size()
    result = pbt_sweep(trainer, fns, out, print_fn=printed.append)
    result["exploit_programs"] = pbt.exploit._cache_size() - compiled
    return out, result, printed


def test_the_exploits_recompile_nothing(trainer, whole):
    """Three exploits with different draws: the epoch was traced once, the gather compiled
    once."""
    assert trainer.trace_counts["epoch"] == 1
    assert whole[1]["exploit_programs"] <= 1  # none where another test compiled this shape


def test_each_exploit_is_in_the_records_and_the_summary(whole):
    out, result, printed = whole
    members = sorted(p.name for p in (out / "runs").iterdir() if p.is_dir())
    records = {m: runlog.read_metrics(out / "runs" / m) for m in members}
    copies = 0
    for m, recs in records.items():
        assert [r["epoch"] for r in recs] == [1, 2, 3, 4]
        for e, r in enumerate(recs, 1):
            assert "pbt_beta" in r
            if "pbt_copied_from" in r:
                copies += 1
                assert r["pbt_exploit"] == e and r["pbt_copied_from"] in members
                assert recs[e]["pbt_beta"] == r["pbt_new_beta"]  # the next epoch trains with it
                donor = records[r["pbt_copied_from"]][e - 1]
                assert r["pbt_new_beta"] in (np.float32(donor["pbt_beta"] * 0.8),
                                             np.float32(donor["pbt_beta"] * 1.25))
                assert r["eval_return"] <= donor["eval_return"]
        assert "pbt_copied_from" not in recs[-1]  # no exploit after the last evaluation
    assert copies == 3  # one of 4 at each of epochs 1, 2 and 3
    info = json.loads((out / "pbt.json").read_text())
    assert info["exploits"] == 3 and info["lineage"][-1]["last_epoch"] == 4
    finals = {m: recs[-1]["eval_return"] for m, recs in records.items()}
    assert info["best"] == max(finals, key=finals.get)
    assert len(info["schedule"]["beta"]) == 4
    assert any(line.startswith("the best member's lineage:") for line in printed)
    assert (out / "pbt_values.png").stat().st_size > 5000
    assert result["diverged"] == []
    from gnc_brax.records import manifest  # ours: --overwrite removes them, and nothing else
    assert {"pbt.json", "pbt_values.png", "summary.csv"} <= set(manifest.entries(out))


def test_a_stopped_population_resumes_bit_for_bit(trainer, fns, whole, tmp_path):
    from gnc_brax.run.driver import Interrupted
    split = tmp_path / "split"
    with pytest.raises(Interrupted):
        pbt_sweep(trainer, fns, split, stop_after_epochs=2)
    pbt_sweep(trainer, fns, split, resume=resumed(split).info)
    same_as_whole(whole[0], split)


def same_as_whole(whole_dir: Path, other: Path):
    for run in (p for p in (whole_dir / "runs").iterdir() if p.is_dir()):
        a = [{k: v for k, v in m.items() if k not in TIMING} for m in runlog.read_metrics(run)]
        b = [{k: v for k, v in m.items() if k not in TIMING}
             for m in runlog.read_metrics(other / "runs" / run.name)]
        assert a == b, run.name
        assert (run / "params.msgpack").read_bytes() == \
            (other / "runs" / run.name / "params.msgpack").read_bytes()
    assert json.loads((whole_dir / "pbt.json").read_text()) == \
        json.loads((other / "pbt.json").read_text())


@pytest.mark.slow
def test_a_population_killed_with_sigkill_resumes_bit_for_bit(whole, tmp_path):
    """kill -9 once the checkpoint of epoch 2 is on disk, then train.py --resume."""
    flags = [x for k, v in TINY.items() for x in (f"--{k}", str(v))]
    out = tmp_path / "killed"
    argv = [sys.executable, str(ROOT / "train.py"), *flags, "--sweep",
            "beta=0.02,0.05,0.1,0.2", "--pbt", "--pbt_every", "1", "--checkpoint_every", "1",
            "--out", str(out), "--compile_cache", ""]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:
            if (out / "checkpoints" / "2").is_dir():
                break
            time.sleep(0.02)
        assert proc.poll() is None, "finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    done = subprocess.run([sys.executable, str(ROOT / "train.py"), "--resume", str(out),
                           "--compile_cache", ""], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "resuming" in done.stdout
    same_as_whole(whole[0], out)


def test_a_diverged_member_is_replaced_at_the_next_exploit_and_counted(trainer, fns, tmp_path,
                                                                       capsys):
    """lr_critic 1e9 diverges within the first epoch; the exploit after it gives both such
    members a healthy donor's state and a moved lr_critic: they learn again and stay counted
    (exit 3)."""
    flags = [x for k, v in TINY.items() for x in (f"--{k}", str(v))]
    import gnc_brax.sweeps as sweep_mod
    real = sweep_mod.run_sweep
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sweep_mod, "run_sweep",
                      lambda *a, **k: real(*a, trainer=trainer, fns=fns, **k))
        out = tmp_path / "div"
        code = train.main(flags + ["--sweep", "lr_critic=3e-4,1e9", "--seeds", "2", "--pbt",
                                   "--pbt_every", "1", "--out", str(out), "--compile_cache", ""])
    printed = capsys.readouterr()
    assert code == 3 and "2 runs diverged" in printed.err
    assert "replaced at the next exploit" in printed.out
    for seed in (0, 1):
        bad = out / "runs" / f"lr_critic=1e+09_seed={seed}"
        recs = runlog.read_metrics(bad)
        first = next(r for r in recs if r.get("diverged"))
        assert "pbt_copied_from" in first and first["pbt_new_lr_critic"] < 1e-3
        assert not any(r.get("diverged") for r in recs[first["epoch"]:])
        assert runlog.read_status(bad)["status"] == "finished"
    assert runlog.read_status(out)["diverged"] == 2
    assert json.loads((out / "pbt.json").read_text())["diverged"] == 2


# --- refusals: one line, exit 2, before anything is built ------------------------------------
CLI = ["--env", "point_mass", "--num_evals", "4", "--compile_cache", ""]


@pytest.mark.parametrize("extra, says", [
    (["--pbt"], "--pbt explores the values that --sweep names"),
    (["--pbt", "--seeds", "4"], "--pbt explores the values that --sweep names"),
    (["--pbt_every", "2", "--sweep", "beta=0,0.1", "--seeds", "2"],
     "without --pbt it would change nothing"),
    (["--pbt", "--sweep", "beta=0,0.1"], "at least 4 members"),
    (["--pbt", "--pbt_every", "4", "--sweep", "beta=0,0.1", "--seeds", "2"],
     "no exploit comes before the last"),
    (["--pbt", "--pbt_every", "0", "--sweep", "beta=0,0.1", "--seeds", "2"],
     "--pbt_every must be a positive integer"),
    (["--pbt", "--runs_per_batch", "2", "--sweep", "beta=0,0.1", "--seeds", "2"],
     "would split the population"),
    (["--pbt", "--algo", "sac", "--learn_alpha", "true", "--sweep", "alpha=0.05,0.1",
      "--seeds", "2"], "--pbt can't move alpha under --learn_alpha"),
])
def test_pbt_flags_that_would_do_nothing_or_cannot_work_are_refused(tmp_path, capsys, extra,
                                                                    says):
    code = train.main(CLI + extra + ["--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and says in err, (code, err)
    assert not (tmp_path / "run").exists()


def test_a_resume_refuses_the_pbt_flags(whole, capsys):
    code = train.main(["--resume", str(whole[0]), "--pbt_every", "2"])
    err = capsys.readouterr().err
    assert code == 2 and "--pbt_every would change it" in err


def test_the_api_takes_pbt(tmp_path):
    import gnc_brax
    from gnc_brax.errors import ConfigError
    with pytest.raises(ConfigError, match="pbt must be True, False or a positive integer"):
        gnc_brax.sweep("point_mass", beta=[0.0, 0.1], seeds=2, pbt=0, print_fn=None)
    with pytest.raises(ConfigError, match="at least 4 members"):
        gnc_brax.sweep("point_mass", beta=[0.0, 0.1], pbt=True, print_fn=None)


@pytest.mark.slow
def test_the_api_returns_the_lineage(tmp_path):
    import gnc_brax
    kwargs = {k: v for k, v in TINY.items() if k not in ("env",)}
    kwargs["num_evals"] = 2
    result = gnc_brax.sweep("point_mass", beta=[0.02, 0.05, 0.1, 0.2], pbt=1, print_fn=None,
                            out=str(tmp_path / "api"), **kwargs)
    assert result["pbt"]["explored"] == ["beta"] and result["pbt"]["exploits"] == 1
    assert result["pbt"]["best"] in result["members"]


@pytest.mark.slow
def test_on_drift_a_population_started_from_bad_betas_moves_to_the_best_ones(tmp_path):
    """Drift's return falls with β (BENCHMARKS "β's response": 49.3 at β = 0, 48.1 at 0.01,
    25.5 at 0.1, 30.7 at 0.2 after 100K steps). 8 members started from β = 0.1 and 0.2, 40K
    steps, an exploit after every evaluation: β falls toward 0 and the return rises to small
    β's. Measured on an Intel Xeon family 6 model 106 CPU (2026-12-22, train.py --env drift
    --sweep beta=0.1,0.2 --seeds 4 --num_timesteps 40000 --num_evals 20, with and without
    --pbt --pbt_every 1): the plain sweep of these 8 members scored a mean of 24.0 (8.0 to
    47.7), this population 44.0 (43.2 to 45.6), every member's β 0.021 to 0.041."""
    import gnc_brax
    result = gnc_brax.sweep("drift", beta=[0.1, 0.2], seeds=4, pbt=1, num_timesteps=40000,
                            num_evals=20, out=str(tmp_path / "drift"), print_fn=None)
    finals = {m: v["metrics"][-1] for m, v in result["members"].items()}
    betas = [f["pbt_beta"] for f in finals.values()]
    assert max(betas) <= 0.08  # every member below both starts
    assert finals[result["pbt"]["best"]]["pbt_beta"] <= 0.05
    assert np.mean([f["eval_return"] for f in finals.values()]) >= 38


@pytest.mark.slow
def test_a_population_sharded_over_four_devices_and_padded(tmp_path):
    """6 members on 4 (forced) host devices: the run axis padded to 8 and sharded; the gather
    crosses devices and the two padding copies are never donors or recipients."""
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + " --xla_force_host_platform_device_count=4")
    flags = [x for k, v in TINY.items() for x in (f"--{k}", str(v))]
    out = tmp_path / "sharded"
    proc = subprocess.run([sys.executable, "train.py", *flags, "--sweep", "beta=0.02,0.05,0.1",
                           "--seeds", "2", "--pbt", "--pbt_every", "1", "--out", str(out),
                           "--compile_cache", ""], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "8 at a time on 4 devices" in proc.stdout, proc.stdout
    members = sorted(d.name for d in (out / "runs").iterdir() if d.is_dir())
    assert len(members) == 6
    copies = [m for name in members for m in runlog.read_metrics(out / "runs" / name)
              if "pbt_copied_from" in m]
    assert len(copies) == 3 and all(m["pbt_copied_from"] in members for m in copies)
