"""The ONNX export (gnc_brax/inspection/export.py): for every online algorithm the file's actions in
onnxruntime equal JAX's deterministic policy on 1,000 random observations (within 1e-5), with a
normalizer far from the identity so that leaving it out fails; bad paths are one line."""
import numpy as np
import pytest

from gnc_brax import agents

onnxruntime = pytest.importorskip("onnxruntime", reason="the onnx extra is not installed "
                                                        "(pip install -e \".[onnx]\")")
pytest.importorskip("jax2onnx", reason="the onnx extra is not installed")


def onnx_actions(model, obs):
    session = onnxruntime.InferenceSession(model.SerializeToString(),
                                           providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["obs"]
    assert [o.name for o in session.get_outputs()] == ["action"]
    return session.run(["action"], {"obs": obs})[0]


def random_obs(n, size, seed=0):
    """Wide enough that the normalizer's clip at ±5 is reached in some coordinates."""
    return (np.random.default_rng(seed).normal(size=(n, size)) * 4.0).astype(np.float32)


@pytest.mark.parametrize("algo", agents.ONLINE_ALGOS)
def test_the_onnx_policy_acts_as_jax_does(algo):
    import jax
    import jax.numpy as jnp
    from gnc_brax.inspection.policy import make_policy_fn
    from gnc_brax.cli import parse
    from gnc_brax.config import make_hyper
    from gnc_brax.inspection.export import policy_onnx
    from gnc_brax.loop import make_train
    _, config, hyper_values, _ = parse(["--env", "point_mass", "--algo", algo,
                                        "--normalize_obs", "true", "--hidden_size", "32",
                                        "--num_envs", "4", "--batch_size", "16",
                                        "--num_eval_envs", "2"])
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(3), make_hyper(algo, hyper_values))
    params = trainer.saved(state)
    size = trainer.obs_size
    norm = params["normalizer"].replace(mean=jnp.linspace(-2.0, 3.0, size),
                                        var=jnp.linspace(0.2, 9.0, size))
    params = {**params, "normalizer": norm}
    make_policy = make_policy_fn(trainer, hyper_values)
    obs = random_obs(1000, size)
    want = np.asarray(jax.jit(make_policy(params))(obs, None)[0])
    got = onnx_actions(policy_onnx(make_policy, params), obs)
    assert got.shape == (1000, trainer.action_size)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    assert np.std(want) > 0.05  # actions that vary: the comparison is not of constants


def test_an_export_to_a_bad_path_is_one_line(tmp_path, capsys):
    from gnc_brax.inspection.cli import main
    for argv, says in [
        (["--onnx", str(tmp_path / "none"), str(tmp_path / "p.onnx")], "no such run folder"),
        (["--onnx", str(tmp_path), str(tmp_path / "p.txt")], "ending in .onnx"),
        (["--onnx", str(tmp_path), str(tmp_path / "no" / "p.onnx")], "no such folder"),
        (["--onnx", str(tmp_path), str(tmp_path / "p.onnx"), "--episodes", "3"],
         "--episodes goes with --eval"),
    ]:
        code, err = main(argv), capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and says in err, err
    assert not list(tmp_path.iterdir())
