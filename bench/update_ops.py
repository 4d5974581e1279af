"""What one gradient update is made of (issue 27 part 4, its CPU half): per algorithm, at an
env's sizes, the StableHLO of ``agent.update`` (ops, matmuls, reductions) and what XLA's CPU
compiler makes of it (fusions, matmul calls, instructions in the entry computation).

    python bench/update_ops.py --env humanoid --batch_size 512 --json $OUT/update_ops.json

On a GPU each fusion and each matmul is about one kernel launch, and at batch 512 an update
is launch-bound, so these counts are the update's cost there up to a constant; the CPU compiler
fuses differently, so its fusion count is a lower bound, not the GPU's number. No env is built:
the sizes are the registry's.
"""
import argparse
import contextlib
import dataclasses
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

ALGOS = ("sac", "gnc", "gnc-vp", "gnc-pr", "td3", "ddpg")


@contextlib.contextmanager
def flat_adam():
    """A variant for counting and timing only (``--flat_adam``; bench.py's ``ALGO:flat_adam=true``):
    each network's Adam step over its parameters raveled into one vector (one fused elementwise
    pass instead of one per weight and bias array). Same arithmetic per entry; the optimizer
    state's layout changes, so it is not what training does. Programs traced inside the block
    use it; the block's end puts the real functions back."""
    from jax.flatten_util import ravel_pytree
    from gnc_brax import updates

    def init(params, lr):
        return updates.optax.inject_hyperparams(updates.optax.adam)(learning_rate=lr).init(
            ravel_pytree(params)[0])

    def step(grads, opt_state, params):
        flat, unravel = ravel_pytree(params)
        moved, opt_state = updates._ADAM.update(ravel_pytree(grads)[0], opt_state, flat)
        return unravel(flat + moved), opt_state
    import importlib
    saved = []
    for name in ("updates", "agents.shared", "agents.sac", "agents.td3", "agents.td3_bc",
                 "agents.iql", "agents.bcq"):  # they import the two by name
        module = importlib.import_module(f"gnc_brax.{name}")
        for attr, fn in (("adam_init", init), ("adam_step", step)):
            if hasattr(module, attr):
                saved.append((module, attr, getattr(module, attr)))
                setattr(module, attr, fn)
    try:
        yield
    finally:
        for module, attr, fn in saved:
            setattr(module, attr, fn)


def counts(algo: str, env: str, batch_size: int) -> dict:
    import jax
    import jax.numpy as jnp
    from envs import get_spec
    from gnc_brax import agents
    from gnc_brax.config import (TrainConfig, default_hyper, make_hyper,
                                 resolve_action_cube)
    from gnc_brax.types import Transition
    spec = get_spec(env)
    config = TrainConfig(env=env, algo=algo, batch_size=batch_size)
    config = dataclasses.replace(config, action_cube=resolve_action_cube(config))
    agent = agents.family(algo).make(algo, config, spec.obs_size, spec.action_size)
    hyper = make_hyper(algo, default_hyper(algo))
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(agent.init, key, hyper)

    def rows(width):
        return jax.ShapeDtypeStruct((batch_size, width), jnp.float32)
    flat = jax.ShapeDtypeStruct((batch_size,), jnp.float32)
    batch = Transition(obs=rows(spec.obs_size), action=rows(spec.action_size), reward=flat,
                       next_obs=rows(spec.obs_size), terminated=flat, truncated=flat)
    lowered = jax.jit(agent.update).lower(state, hyper, batch, key, jnp.int32(0))
    stablehlo = lowered.as_text()
    ops = re.findall(r"= (stablehlo\.[a-z_]+)", stablehlo)
    hlo = lowered.compile().as_text()
    entry = hlo[hlo.index("ENTRY"):]
    entry = entry[:entry.index("\n}")]
    instructions = [line for line in entry.splitlines()[1:] if "=" in line]
    return {
        "algo": algo, "env": env, "batch_size": batch_size,
        "stablehlo_ops": len(ops),
        "stablehlo_matmuls": ops.count("stablehlo.dot_general"),
        "stablehlo_reductions": ops.count("stablehlo.reduce"),
        "cpu_entry_instructions": len(instructions),
        "cpu_fusions": sum(" fusion(" in line for line in instructions),
        "cpu_matmul_calls": sum(("custom-call(" in line and "matmul" in line.lower())
                                or " dot(" in line for line in hlo.splitlines()),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="humanoid")
    p.add_argument("--batch_size", type=int, default=512)
    p.add_argument("--algos", default=",".join(ALGOS))
    p.add_argument("--flat_adam", action="store_true", help=flat_adam.__doc__.split(":")[0])
    p.add_argument("--json", default=None, help="also write the rows here")
    args = p.parse_args()
    import jax
    rows = []
    for algo in args.algos.split(","):
        with flat_adam() if args.flat_adam else contextlib.nullcontext():
            row = counts(algo, args.env, args.batch_size)
        rows.append({**row, "flat_adam": args.flat_adam})
        print(json.dumps(rows[-1]), flush=True)
        if args.json:  # after every row: a cut-off run keeps what it counted
            Path(args.json).write_text(json.dumps({"device": str(jax.devices()[0]),
                                                   "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
