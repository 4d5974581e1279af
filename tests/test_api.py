"""gnc_brax from Python (gnc_brax/api.py): an env class that only this file defines trains,
resumes and is evaluated through the policy it returns and the one read back from its folder;
bad arguments raise before anything compiles; ``--env package.module:function`` on the CLI."""
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

import gnc_brax
from gnc_brax import api

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(num_envs=4, num_timesteps=96, num_evals=2, batch_size=16, grad_updates_per_step=2,
            min_replay_size=16, num_eval_envs=2, episode_length=10, max_replay_size=64,
            hidden_size=16, critic_layers=1, policy_layers=1, print_fn=None)


class Drift(Env):
    """A point on a line pushed towards 0 (reward 1 - |x|): the registry does not know it."""

    def reset(self, rng):
        x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=x, obs=jnp.concatenate([x, jnp.ones(1)]), reward=zero,
                     done=zero, metrics={}, info={})

    def step(self, state, action):
        x = jnp.clip(state.pipeline_state + 0.2 * jnp.clip(action, -1, 1), -2.0, 2.0)
        return state.replace(pipeline_state=x, obs=jnp.concatenate([x, jnp.ones(1)]),
                             reward=1.0 - jnp.abs(x[0]), done=jnp.zeros(()))

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"


def make_drift():
    return Drift()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "run"
    seen = []
    make_policy, params, metrics = gnc_brax.train(
        Drift(), out=str(out), progress_fn=lambda step, m: seen.append((step, m)), **TINY)
    return out, make_policy, params, metrics, seen


def test_an_env_of_the_test_file_trains(trained):
    out, make_policy, params, metrics, seen = trained
    assert [m["epoch"] for _, m in seen] == [1, 2]  # progress_fn after every evaluation
    assert [step for step, _ in seen] == [56, 96] and seen[-1][1] == metrics
    info = json.loads((out / "config.json").read_text())
    assert info["config"]["env"] == f"python:{Drift.__module__}.Drift"
    assert np.isfinite(metrics["eval_return"])
    assert {"policy", "critic", "normalizer"} <= set(params)


def test_the_env_object_travels_in_the_request_and_nothing_keeps_it(trained):
    """Issue 53 part 1: a user's env object is carried by the request (``RunRequest.env``, an
    ``EnvSpec``) and registered nowhere: once ``gnc_brax.train`` has returned, nothing in the
    process knows it (the next call is handed it again), and its name alone is refused."""
    import envs
    from gnc_brax.config import ConfigError
    from gnc_brax.request import from_keywords
    out, name = trained[0], f"python:{Drift.__module__}.Drift"
    with pytest.raises(envs.UnknownEnvError, match="pass it again"):
        envs.get_spec(name)
    with pytest.raises(ValueError, match="pass it again"):
        gnc_brax.load_policy(out)
    with pytest.raises(ConfigError, match="pass it again"):
        from_keywords(name, {"num_envs": 4})
    named, spec = api.env_of(Drift())
    request = from_keywords(spec, {"num_envs": 4})
    assert named == name and request.env is spec and request.config.env == name
    assert (spec.obs_size, spec.action_size, spec.episode_length) == (2, 1, 1000)


def test_the_policy_is_the_one_the_run_saved_and_evaluated(trained):
    out, make_policy, params, _, _ = trained
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 2))
    action, extras = jax.jit(make_policy(params))(obs, None)
    assert action.shape == (64, 1) and extras == {} and bool(jnp.all(jnp.abs(action) <= 1))
    loaded_policy, loaded = gnc_brax.load_policy(out, environment=Drift())
    np.testing.assert_array_equal(loaded_policy(loaded)(obs, None)[0], action)
    # The deterministic policy is the evaluation's: the run's own policy_fn on its saved parts.
    from gnc_brax.inspection.run import policy_of
    from gnc_brax.loop import make_train
    from gnc_brax.run.runner import resume_config
    config, _, _ = resume_config(out, config_num_timesteps(out) * 2, api.env_of(Drift())[1])
    np.testing.assert_array_equal(policy_of(make_train(config, env=Drift()), loaded)(obs), action)
    # Sampling: the key decides, and differs from the mean.
    sample = make_policy(params, deterministic=False)
    a1, a2 = (sample(obs, jax.random.PRNGKey(k))[0] for k in (2, 3))
    assert not np.array_equal(a1, a2) and not np.array_equal(a1, action)


def config_num_timesteps(out):
    return json.loads((out / "config.json").read_text())["config"]["num_timesteps"]


def test_a_run_of_the_test_files_env_resumes(trained, tmp_path):
    import shutil
    out = tmp_path / "run"
    shutil.copytree(trained[0], out)
    before = (out / "metrics.jsonl").read_text().splitlines()
    _, _, metrics = gnc_brax.train(Drift(), resume=str(out), num_timesteps=136, print_fn=None)
    after = (out / "metrics.jsonl").read_text().splitlines()
    assert after[:2] == before and len(after) == 3 and metrics["epoch"] == 3
    # Another process (the CLI) cannot rebuild an env object: one line saying to pass it
    # again, exit 2, nothing written.
    import subprocess
    done = subprocess.run([sys.executable, "train.py", "--resume", str(out), "--num_timesteps",
                           "176"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "pass it again: gnc_brax.train(env, resume=RUN_DIR)" in done.stderr
    assert (out / "metrics.jsonl").read_text().splitlines() == after


@pytest.mark.parametrize("kwargs, error, says", [
    (dict(num_envs=0), ValueError, "^num_envs must be a positive integer, got 0$"),
    (dict(beta=float("nan")), ValueError, "^beta must be a finite number"),
    (dict(algo="td3", alpha=0.2), ValueError, "^alpha is not read by td3"),
    (dict(learning_rate=-1.0), ValueError, "^learning_rate must be > 0"),  # Brax's name, given
    (dict(no_such_flag=1), ValueError, "^unknown keyword no_such_flag$"),
    (dict(num_timesteps=10), ValueError, r"^num_timesteps 10 is too small .* the prefill of "
     r"\d+ random-action steps first \(min_replay_size"),  # TINY's Brax name for learning_starts
])
def test_bad_arguments_raise_before_anything_compiles(kwargs, error, says):
    """Issue 42 part 4: in the words of the keywords passed, not of train.py's flags."""
    with pytest.raises(error, match=says):
        gnc_brax.train(Drift(), **{**TINY, **kwargs})


def test_not_an_env_is_a_type_error():
    with pytest.raises(TypeError, match="brax.envs.Env or a MuJoCo Playground MjxEnv"):
        gnc_brax.train(object(), **TINY)
    with pytest.raises(TypeError, match="eval_env: environment object has no reset"):
        gnc_brax.train(Drift(), eval_env=object(), **TINY)
    with pytest.raises(TypeError, match="randomization_fn"):
        gnc_brax.train(Drift(), randomization_fn=3, **TINY)


def test_the_cli_takes_an_importable_env_factory(tmp_path, capsys):
    sys.path.insert(0, str(ROOT))
    import train
    argv = ["--env", "tests.test_api:make_drift", "--num_envs", "4", "--num_timesteps", "96",
            "--num_evals", "2", "--batch_size", "16", "--grad_updates_per_step", "2",
            "--learning_starts", "16", "--num_eval_envs", "2", "--episode_length", "10",
            "--buffer_size", "64", "--hidden_size", "16", "--out", str(tmp_path / "run")]
    assert train.main(argv) == 0
    info = json.loads((tmp_path / "run" / "config.json").read_text())
    assert info["config"]["env"] == "tests.test_api:make_drift"
    assert train.main(["--env", "tests.test_api:no_such", "--out", str(tmp_path / "x")]) == 2
    assert "can't import no_such from tests.test_api" in capsys.readouterr().err
    if not has_onnx():
        return
    # `python -m gnc_brax.inspection --onnx` of that folder (its main, in this process: a
    # subprocess would only add the imports): the same actions as the run's policy.
    import onnxruntime
    from gnc_brax.inspection.cli import main as inspection_main
    capsys.readouterr()
    code = inspection_main(["--onnx", str(tmp_path / "run"), str(tmp_path / "policy.onnx")])
    printed = capsys.readouterr()
    assert code == 0 and "wrote" in printed.out, printed.err
    assert "obs [batch, 2] float32 -> action" in printed.out
    make_policy, params = gnc_brax.load_policy(tmp_path / "run")
    obs = np.random.default_rng(0).normal(size=(1000, 2)).astype(np.float32) * 3
    session = onnxruntime.InferenceSession(str(tmp_path / "policy.onnx"),
                                           providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(["action"], {"obs": obs})[0],
                               make_policy(params)(obs, None)[0], atol=1e-5)


def test_a_sweep_returns_every_member_and_the_summary():
    result = gnc_brax.sweep(Drift(), beta=[0.0, 0.05], seeds=2, **TINY)
    assert sorted(result["members"]) == ["beta=0.05_seed=0", "beta=0.05_seed=1",
                                         "beta=0_seed=0", "beta=0_seed=1"]
    assert result["diverged"] == []
    for row in result["summary"]:
        finals = [m["metrics"][-1]["eval_return"] for m in result["members"].values()
                  if m["swept"]["beta"] == row["beta"]]
        assert row["seeds"] == 2 and row["diverged"] == 0
        np.testing.assert_allclose(row["mean"], np.mean(finals), rtol=1e-6)
        np.testing.assert_allclose(row["std"], np.std(finals, ddof=1), rtol=1e-6)
    assert {row["beta"] for row in result["summary"]} == {0.0, 0.05}
    with pytest.raises(ValueError, match="sweep beta: 0.0 and 0.0"):
        gnc_brax.sweep(Drift(), beta=[0.0, 0.0], **TINY)


def readme_blocks():
    text = (ROOT / "README.md").read_text().split("## From Python", 1)[1].split("\n## ", 1)[0]
    return [block.split("```", 1)[0] for block in text.split("```python\n")[1:]]


def test_the_readmes_example_runs_as_written(tmp_path, monkeypatch):
    if not has_onnx():
        pytest.skip("the README's example exports to ONNX: the onnx extra is not installed")
    (train_block,) = readme_blocks()
    monkeypatch.chdir(tmp_path)
    printed = []
    monkeypatch.setattr("builtins.print", lambda *a, **k: printed.append(" ".join(map(str, a))))
    scope = {"__name__": "readme"}
    exec(compile(train_block, "README.md", "exec"), scope)
    assert (tmp_path / "drift.png").stat().st_size > 5000
    assert len(scope["history"]) == 4 and printed[-1].startswith("gnc's action at x=0.5")
    # Both learned: 50 steps of reward 1 - |x| from |x| up to 1; standing still scores about 25.
    said = {line.split(":")[0]: float(line.split("eval return ")[1].split()[0])
            for line in printed if "eval return" in line}
    assert set(said) == {"sac (β = 0)", "gnc (β = 0.05)"}, printed
    assert min(said.values()) > 35, printed
    assert said["gnc (β = 0.05)"] == pytest.approx(scope["metrics"]["eval_return"], abs=0.05)
    assert (tmp_path / "runs" / "drift-sac" / "metrics.jsonl").exists()
    # The ONNX file it wrote gives JAX's actions (docs/python-api.md's robot loop reads one so).
    import onnxruntime as ort
    session = ort.InferenceSession(str(tmp_path / "drift.onnx"),
                                   providers=["CPUExecutionProvider"])
    observations = np.array([[0.5, 1.0], [-1.2, 1.0], [1.9, 1.0]], np.float32)
    got = session.run(["action"], {"obs": observations})[0]
    want = scope["policy"](jnp.asarray(observations), None)[0]
    np.testing.assert_allclose(got, want, atol=1e-5)


def has_onnx() -> bool:
    import importlib.util
    return all(importlib.util.find_spec(m) for m in ("jax2onnx", "onnxruntime"))


def test_a_stopped_runs_policy_is_read_from_its_checkpoint(tmp_path):
    """No params.msgpack yet: load_policy reads the latest checkpoint; the policy it gives
    scores, in the run's own evaluation episodes, what metrics.jsonl recorded for that epoch."""
    from gnc_brax.acting import eval_key, evaluate
    from gnc_brax.request import from_keywords
    from gnc_brax.run.runner import train_run
    out = tmp_path / "run"
    _, spec = api.env_of(Drift())
    settings = {k: v for k, v in TINY.items() if k != "print_fn"}
    r = from_keywords(spec, settings)
    config, hyper = r.config, r.hyper
    try:  # issue 42 part 4: a script's own `except KeyboardInterrupt` catches the stop
        train_run(config, hyper, out, env=r.env, stop_after_epochs=1, print_fn=lambda _: None)
    except KeyboardInterrupt as stop:
        assert isinstance(stop, gnc_brax.Interrupted) and stop.code == 143  # as a SIGTERM
    else:
        pytest.fail("not stopped")
    assert not (out / "params.msgpack").exists()
    make_policy, params = gnc_brax.load_policy(out, environment=Drift())
    policy = make_policy(params)
    returns, _ = jax.jit(lambda k: evaluate(Drift(), lambda o: policy(o, None)[0], k,
                                            config.num_eval_envs, 10))(
        eval_key(jax.random.PRNGKey(config.seed), 1))
    recorded = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    np.testing.assert_allclose(float(jnp.mean(returns)), recorded["eval_return"], rtol=1e-5)


def test_a_users_print_fn_gets_whole_lines_from_two_threads():
    """Issue 42 part 4: with print_fn=print a resume printed '...compilation started)compiled
    in 73.6s' and an empty line: the compile watcher's thread and the loop wrote at once, and
    print writes a line and its newline apart. The guarded print_fn takes one line at a time."""
    import io
    import threading
    import time
    from gnc_brax.run import console
    out = io.StringIO()

    def slow_print(line):  # print's two writes, with the room between them a thread needs
        out.write(line)
        time.sleep(0.001)
        out.write("\n")
    guarded = console.guarded(slow_print)
    threads = [threading.Thread(target=lambda n=n: [guarded(f"line {n}") for _ in range(50)])
               for n in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(out.getvalue().splitlines()) == sorted([f"line {n}" for n in range(2)] * 50)
