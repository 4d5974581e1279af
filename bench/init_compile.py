"""The init program's cost (issue 27 part 5): ``python bench/init_compile.py [ENV]`` prints
its StableHLO size, trace + lower and XLA compile seconds, cold (no compile cache)."""
import json
import sys
import time

import jax

t0 = time.perf_counter()
from gnc_brax.config import TrainConfig, default_hyper, make_hyper  # noqa: E402
from gnc_brax.loop import make_train  # noqa: E402

env = sys.argv[1] if len(sys.argv) > 1 else "humanoid"
config = TrainConfig(env=env, num_envs=16, batch_size=16, num_eval_envs=4, buffer_size=1000,
                     learning_starts=16)
trainer = make_train(config)
hyper = make_hyper("gnc", default_hyper("gnc"))
t1 = time.perf_counter()
lowered = jax.jit(trainer.init).lower(jax.random.PRNGKey(0), hyper)
t2 = time.perf_counter()
compiled = lowered.compile()
t3 = time.perf_counter()
jax.block_until_ready(compiled(jax.random.PRNGKey(0), hyper))
print(json.dumps({"env": env, "build_s": round(t1 - t0, 1), "trace_lower_s": round(t2 - t1, 1),
                  "compile_s": round(t3 - t2, 1),
                  "stablehlo_lines": lowered.as_text().count("\n")}))
