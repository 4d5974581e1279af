"""A run's policy read back from its folder, in Brax's shape: ``load_policy(RUN_DIR) ->
(make_policy, params)`` (``gnc_brax.load_policy``, ``export_onnx``): a finished run's final
parameters, else its latest checkpoint's, verified as a resume verifies it."""
from pathlib import Path

import jax

from envs.registry import env_of
from gnc_brax import normalizer
from gnc_brax.config import default_hyper, make_hyper
from gnc_brax.errors import ConfigError
from gnc_brax.inspection.run import InspectError, load_params, open_run, restore
from gnc_brax.records import checkpoint, runlog
from gnc_brax.run.runner import run_identity


def make_policy_fn(trainer, hyper_values: dict):
    """Brax's ``make_policy``: ``(params, deterministic=True) -> policy(obs, key)``."""
    hyper = make_hyper(trainer.config.algo, hyper_values)
    norm_on = trainer.config.normalize_obs

    def make_policy(params, deterministic: bool = True):
        def policy(obs, key=None):
            x = normalizer.apply(params["normalizer"], obs, norm_on)
            if deterministic:
                return trainer.agent.act(params, hyper, x, None), {}
            return trainer.agent.explore(params, hyper, x, key), {}
        return policy
    return make_policy


def load_policy(run_dir, environment=None):
    """A run's ``(make_policy, params)``, read from its folder: a finished run's final
    parameters (params.msgpack), else those of its latest checkpoint (a stopped or still
    running run). ``environment``: for an env the registry does not know, the object that
    ``gnc_brax.train`` was given; a name or object of another env than the run's is refused."""
    name, user = (None, None) if environment is None else env_of(environment)
    try:
        run = open_run(run_dir, user=user)
        if name is not None and name != run.config.env:  # never ignored
            raise ConfigError(f"environment {name!r}: the run in {run.path} trained "
                              f"{run.config.env}; pass that env, or leave environment out for "
                              f"an env the registry knows")
        own = default_hyper(run.config.algo)
        hyper = {k: v for k, v in run.info.get("hyper", {}).items() if k in own}
        if (run.path / runlog.PARAMS).exists() or not _has_checkpoint(run.path):
            trainer, params = restore(run, load_params(run))
        else:
            trainer, params = _from_checkpoint(run, hyper)
    except InspectError as e:
        raise ValueError(str(e)) from None
    return make_policy_fn(trainer, hyper), params


def _has_checkpoint(run_dir: Path) -> bool:
    return checkpoint.latest(run_dir) is not None


def _from_checkpoint(run, hyper_values: dict):
    """(trainer, saved parts) of the run's latest checkpoint, verified as a resume verifies it."""
    from gnc_brax.loop import make_train  # lazy: mujoco (after --render chose its OpenGL)
    trainer = make_train(run.config, env=run.spec)
    hyper = make_hyper(run.config.algo, hyper_values)
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(run.config.seed), hyper)
    state, _, _ = checkpoint.restore(run.path, template, run_identity(run.config, hyper_values))
    return trainer, trainer.saved(state)
