"""Where a trained policy sits on Drift, against where eq. (14) would put it with the true Q.

    python bench/drift_bias.py RUN_OR_SWEEP_DIR ... [--json out.json]

Drift (``envs/tiny.py``): ``x' = clip(x + 0.2 a, -2, 2)``, reward ``1 - |x'|``. Its optimal
action moves x to 0 (``a* = clip(-x/0.2, -1, 1)``), and eq. (14)'s objective on the true Q
moves that by at most β (``tests/test_drift_theory.py``), so the closed loop would settle
within 0.2 β of 0. For each run this prints:

* ``a(0)``: the trained deterministic policy's action at x = 0 (the closed form: 0 to +β);
* ``settle``: where its closed loop ends after 50 steps from x0 = ±1 (the closed form: |x| ≤ 0.2β);
* the closed form's own returns, last (the optimal policy's, and eq. (14)'s maximizer's);
* ``curv/slope``: on states the policy visits and its own sampled actions, the median over
  samples of ``β/√|A| |Σ_j ∂²Q/∂a ∂a_j|`` against ``|∂Q/∂a|`` of the run's first critic: how
  much of the actor's push through eq. (14) is the critic's curvature, a quantity the TD loss
  never fits (the value of the ratio at the run's own β; a β = 0 run is read at β = 0.05).
"""
import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

READ_AT_BETA = 0.05  # the ratio of a run without the regularizer, as if it had Table 1's β


def probe(run_dir: Path) -> dict:
    from gnc_brax import normalizer
    from gnc_brax.config import resolve_action_cube
    from gnc_brax.inspection import run as inspect_run
    run = inspect_run.open_run(run_dir)
    trainer, params = inspect_run.restore(run, inspect_run.load_params(run))
    nets = trainer.agent.extra["networks"]
    beta = float(run.info.get("hyper", {}).get("beta", 0.0)) or READ_AT_BETA
    norm = lambda obs: normalizer.apply(params["normalizer"], obs, trainer.config.normalize_obs)
    act = jax.jit(lambda obs: nets.deterministic(params["policy"], norm(obs)))
    obs_of = lambda x: jnp.stack([x, jnp.ones_like(x)], -1)
    a0 = float(act(obs_of(jnp.zeros(1)))[0, 0])
    x = jnp.array([-1.0, 1.0])
    visited = []
    for _ in range(50):
        visited.append(x)
        x = jnp.clip(x + 0.2 * jnp.clip(act(obs_of(x))[:, 0], -1, 1), -2, 2)
    states = obs_of(jnp.concatenate(visited))
    actions, _ = nets.sample(params["policy"], norm(states), jax.random.PRNGKey(0))
    critic = jax.tree_util.tree_map(lambda t: t[0], params["critic"])
    q_of = lambda a, o: nets.critic_apply_one(critic, o[None], a[None])[0]
    slope = jax.vmap(jax.grad(q_of))(actions, norm(states))
    curvature = jax.vmap(jax.jacfwd(jax.grad(q_of)))(actions, norm(states)).sum(-1)
    k = beta / np.sqrt(actions.shape[-1])
    ratio = float(np.median(np.abs(k * curvature) / np.maximum(np.abs(slope), 1e-12)))
    return {"run": os.path.relpath(run_dir), "algo": run.config.algo, "beta": float(
        run.info.get("hyper", {}).get("beta", 0.0)), "action_cube": resolve_action_cube(run.config),
        "num_critics": run.config.num_critics,
        "eval_return": float(run.metrics[-1]["eval_return"]), "a_at_0": a0,
        "settle": [float(v) for v in x], "curv_over_slope": ratio}


def closed_form_returns(beta: float = READ_AT_BETA, starts: int = 100001) -> tuple:
    """Mean 50-step return from x0 uniform in [-1, 1] of the optimal policy, and of eq. (14)'s
    maximizer on the true Q (the optimal action + β, tests/test_drift_theory.py)."""
    x0 = np.linspace(-1.0, 1.0, starts)
    out = []
    for shift in (0.0, beta):
        x, total = x0, np.zeros_like(x0)
        for _ in range(50):
            x = np.clip(x + 0.2 * np.clip(np.clip(-x / 0.2, -1, 1) + shift, -1, 1), -2, 2)
            total += 1 - np.abs(x)
        out.append(float(total.mean()))
    return tuple(out)


def runs_of(path: Path):
    return sorted(p for p in (path / "runs").iterdir()) if (path / "runs").is_dir() else [path]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dirs", nargs="+", type=Path)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    rows = [probe(r) for d in args.dirs for r in runs_of(d)]
    print(f"{'run':<44} {'algo':<7} {'beta':>6} {'a^3':>4} {'Qs':>3} {'return':>7} {'a(0)':>7} "
          f"{'settle':>15} {'curv/slope':>10}")
    for r in rows:
        print(f"{Path(r['run']).parent.parent.name + '/' + Path(r['run']).name:<44.44} "
              f"{r['algo']:<7} {r['beta']:>6g} {'on' if r['action_cube'] else 'off':>4} {r['num_critics']:>3} "
              f"{r['eval_return']:>7.1f} {r['a_at_0']:>+7.3f} "
              f"{r['settle'][0]:>+7.3f},{r['settle'][1]:>+7.3f} {r['curv_over_slope']:>10.2f}")
    best, nudged = closed_form_returns()
    print(f"closed form: the optimal policy scores {best:.1f}; eq. (14)'s maximizer on the true "
          f"Q (optimum + {READ_AT_BETA}) {nudged:.1f}, settling {0.2 * READ_AT_BETA:.2f} from 0")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
