"""Raw MJX stepping, JAX implementation against MuJoCo Warp's, on Brax's own XMLs, one process:
the script of ../shared/results/2026-12-23-h100-warp-physics/ with the solver options chosen.

    SOLVER=brax MODELS=humanoid,hopper python bench/physics_settings.py 1024 8192

For each model and batch size, jit(vmap(step)) scanned over STEPS physics steps, timed after a
warm-up call; prints physics steps/s per implementation. SOLVER=xml keeps the XML's options;
SOLVER=brax sets the ones brax/envs/humanoid.py gives its MJX model (Newton, 1 iteration, 4 line
searches, no Euler damping) on every model; SOLVER=cg the same with CG. Warp's per-world overflow
print is switched off, as envs/warp.py does (at 1 iteration it prints every step).
"""
import os, sys, time
import brax, jax, jax.numpy as jnp, mujoco
from mujoco import mjx

ASSETS = os.path.join(os.path.dirname(brax.__file__), "envs", "assets")  # Brax's own XMLs
STEPS = int(os.environ.get("STEPS", 200))
sizes = [int(x) for x in sys.argv[1:]] or [1024, 8192]
print(jax.devices(), mujoco.__version__, flush=True)
for name in os.environ.get("MODELS", "humanoid,hopper").split(","):
    m = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, f"{name}.xml"))
    solver = os.environ.get("SOLVER", "xml")
    if solver in ("brax", "cg"):
        m.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON if solver == "brax" else mujoco.mjtSolver.mjSOL_CG
        m.opt.iterations = 1; m.opt.ls_iterations = 4
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    print(name, "solver", int(m.opt.solver), "iterations", m.opt.iterations, "ls", m.opt.ls_iterations, flush=True)
    for impl in os.environ.get("IMPLS", "jax,warp").split(","):
        for n in sizes:
            try:
                kw = dict(naconmax=n * 64, njmax=256) if impl == "warp" else {}
                mx = mjx.put_model(m, impl=impl)
                if impl == "warp":
                    mx = mx.replace(opt=mx.opt.replace(_impl=mx.opt._impl.replace(warn_overflow=0)))
                d0 = mjx.make_data(m, impl=impl, **kw)
                keys = jax.random.split(jax.random.PRNGKey(0), n)
                def init(k):
                    return d0.replace(qpos=d0.qpos + 0.01 * jax.random.normal(k, d0.qpos.shape))
                batch = jax.jit(jax.vmap(init))(keys)
                def run(d):
                    def body(d, _):
                        d = d.replace(ctrl=0.1 * jnp.sin(d.time) * jnp.ones_like(d.ctrl))
                        return mjx.step(mx, d), None
                    return jax.lax.scan(body, d, None, length=STEPS)[0]
                f = jax.jit(jax.vmap(run))
                t0 = time.perf_counter(); out = f(batch); jax.block_until_ready(out.qpos); tc = time.perf_counter() - t0
                t0 = time.perf_counter(); out = f(out); jax.block_until_ready(out.qpos); dt = time.perf_counter() - t0
                ok = bool(jnp.all(jnp.isfinite(out.qpos)))
                print(f"{name:9s} {impl:5s} nworld {n:6d}: {n * STEPS / dt / 1e6:8.3f} M physics steps/s "
                      f"(first call {tc:.1f} s, finite {ok})", flush=True)
            except Exception as e:
                print(f"{name:9s} {impl:5s} nworld {n:6d}: failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
