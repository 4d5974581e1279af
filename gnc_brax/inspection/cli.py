"""``train.py --eval RUN_DIR``: see what a run learned.

Loads a finished run's final policy and runs deterministic episodes. Without ``--seed`` and
``--episodes`` they use the key of the run's own last evaluation, so the printed return is the
one the run reported. Episode 0 of them can be rendered to MP4 with MuJoCo's offscreen renderer
(``--render``), written as a self-contained HTML viewer that needs no network (``--html``), or
that viewer served on localhost (``--serve``):

    python train.py --eval runs/point_mass-gnc-... [--episodes N] [--seed S]
        [--render episode.mp4] [--html episode.html] [--serve [--port P]]
    python -m gnc_brax.inspection --onnx RUN_DIR policy.onnx

Bad input (no such folder, not a run folder, corrupt params) is one line on stderr and exit
code 2; no OpenGL for ``--render`` is one line on stderr and exit code 1.
"""
import math
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np

from gnc_brax.records import runlog
from gnc_brax.cli import OneLineParser, parse_int
from gnc_brax.config import ConfigError
from gnc_brax.inspection.episodes import evaluate_policy, record_episode
from gnc_brax.inspection.render import choose_gl_backend, render_frames, write_mp4
from gnc_brax.inspection.run import PROG, InspectError, code_changed, load_params, open_run, restore
from gnc_brax.inspection.scene import frame_episode, geom_poses
from gnc_brax.inspection.viewer import serve_page, viewer_page, viewer_scene
from gnc_brax.compile_cache import COMPILE_CACHE_HELP, default_compile_cache, use_compile_cache
from gnc_brax.run.entry import run_entry
from gnc_brax.inspection.export import export_onnx

DEFAULT_PORT = 8000


def build_parser(prog: str = PROG) -> OneLineParser:
    parser = OneLineParser(prog=prog, allow_abbrev=False,
                           description="Evaluate, render and view the final policy of a run.")
    parser.add_argument("--eval", dest="run_dir", default=None, metavar="RUN_DIR",
                        help="a finished run folder")
    parser.add_argument("--onnx", nargs=2, default=None, metavar=("RUN_DIR", "OUT.onnx"),
                        help="write the run's deterministic policy (normalizer inside) as an "
                             "ONNX file: obs [batch, obs_size] -> action (the onnx extra)")
    parser.add_argument("--env", default=None, metavar="PACKAGE.MODULE:FUNCTION",
                        help="the run's env, where it is a factory of yours: named here, it is "
                             "imported (a name in a run folder alone never is: its code would "
                             "run) [default: none needed for a registry env]")
    parser.add_argument("--episodes", type=parse_int, default=None, metavar="N",
                        help="deterministic episodes [default: the run's num_eval_envs]")
    parser.add_argument("--seed", type=parse_int, default=None, metavar="S",
                        help="derive the episodes' keys from this seed [default: the run's, "
                             "giving the episodes of its last evaluation]")
    parser.add_argument("--render", metavar="OUT.mp4", default=None,
                        help="write episode 0 as an MP4 (MuJoCo's offscreen renderer; "
                             "MUJOCO_GL picks EGL or OSMesa)")
    parser.add_argument("--html", metavar="OUT.html", default=None,
                        help="write episode 0 as a self-contained HTML viewer (works offline)")
    parser.add_argument("--serve", action="store_true",
                        help="serve that viewer on localhost until Ctrl-C")
    parser.add_argument("--port", type=parse_int, default=None, metavar="P",
                        help=f"port for --serve; 0 picks a free one [default: {DEFAULT_PORT}]")
    parser.add_argument("--compile_cache", default=default_compile_cache(), help=COMPILE_CACHE_HELP)
    return parser


def _check_output(path: Optional[str], flag: str, suffix: str) -> Optional[Path]:
    if path is None:
        return None
    out = Path(path)
    if out.suffix.lower() != suffix:
        raise InspectError(f"{flag} writes {suffix[1:].upper()}: give a path ending in {suffix}")
    if not out.parent.is_dir():
        raise InspectError(f"{flag} {out}: no such folder {out.parent}")
    return out


def parse_args(argv: List[str], prog: str = PROG):
    try:
        args = build_parser(prog).parse_args(argv)
    except ConfigError as e:
        raise InspectError(str(e))
    if (args.run_dir is None) == (args.onnx is None):
        raise InspectError("give --eval RUN_DIR or --onnx RUN_DIR OUT.onnx")
    if args.onnx is not None:
        used = [f for f in ("episodes", "seed", "render", "html", "port")
                if getattr(args, f) is not None] + (["serve"] if args.serve else [])
        if used:
            raise InspectError(f"--onnx writes the policy only: --{used[0]} goes with --eval")
        return args
    if args.seed is not None and not 0 <= args.seed < 2 ** 32:
        raise InspectError(f"--seed must be in 0..2^32-1, as a run's, got {args.seed}")
    if args.episodes is not None and args.episodes <= 0:
        raise InspectError(f"--episodes must be a positive integer, got {args.episodes}")
    if args.port is not None and not args.serve:
        raise InspectError("--port goes with --serve")
    args.port = DEFAULT_PORT if args.port is None else args.port
    if not 0 <= args.port <= 65535:
        raise InspectError(f"--port must be in 0..65535, got {args.port}")
    args.render = _check_output(args.render, "--render", ".mp4")
    args.html = _check_output(args.html, "--html", ".html")
    return args


def obs_width(path: Path) -> str:
    import onnx
    dims = onnx.load(str(path)).graph.input[0].type.tensor_type.shape.dim
    return str(dims[-1].dim_value)


def describe(values: np.ndarray) -> str:
    return (f"mean {np.mean(values):.4f}  std {np.std(values):.4f}  "
            f"min {np.min(values):.4f}  max {np.max(values):.4f}")


def describe_lengths(lengths: np.ndarray) -> str:
    return f"mean {np.mean(lengths):.1f}  min {np.min(lengths)}  max {np.max(lengths)}"


def run_inspect(args) -> int:
    if args.onnx is not None:
        try:
            path = export_onnx(*args.onnx, environment=args.env)
        except ValueError as e:  # ConfigError, or load_policy's one line
            raise InspectError(str(e)) from None
        print(f"wrote {path}: obs [batch, {obs_width(path)}] float32 -> action (ONNX, "
              f"{path.stat().st_size / 1024:.0f} KiB)")
        return 0
    run = open_run(args.run_dir, env=args.env, replayed=True)
    state_dict = load_params(run)
    if args.render:  # before anything imports MuJoCo
        choose_gl_backend()
    import jax
    from gnc_brax.acting import eval_key  # lazy: mujoco
    use_compile_cache(args.compile_cache)
    config = run.config
    trainer, params = restore(run, state_dict)
    seed = config.seed if args.seed is None else args.seed
    episodes = config.num_eval_envs if args.episodes is None else args.episodes
    key = eval_key(jax.random.PRNGKey(seed), run.last_epoch)
    returns, lengths = evaluate_policy(trainer, params, key, episodes)

    steps = run.metrics[-1].get("env_steps") if run.metrics else None
    print(f"{run.path}: {config.algo} on {config.env}, seed {config.seed}, final policy"
          + (f" after {runlog.format_count(steps)} env steps" if steps else ""))
    same = seed == config.seed and episodes == config.num_eval_envs
    print(f"{episodes} deterministic episodes with the key of evaluation {run.last_epoch} "
          f"from seed {seed}" + (" (the run's own)" if same else ""))
    print(f"return: {describe(returns)}")
    print(f"length: {describe_lengths(lengths)}")
    if same and run.metrics and run.metrics[-1].get("eval_return") is not None:
        last = run.metrics[-1]
        std = last.get("eval_return_std")
        matches = math.isclose(float(np.mean(returns)), last["eval_return"], rel_tol=1e-4,
                               abs_tol=1e-4)
        print(f"the run reported at evaluation {run.last_epoch}: return "
              f"{last['eval_return']:.4f} (std {math.nan if std is None else std:.4f})"
              + ("" if matches else " (differs: " + code_changed(run.info) + ")"))
    if not (args.render or args.html or args.serve):
        return 0

    # Episode 0 of the evaluation above: evaluate() resets env i with split(key, n)[i].
    episode = record_episode(trainer, params, jax.random.split(key, episodes)[0])
    print(f"episode 0: return {episode.rewards.sum():.4f}, {episode.length} steps")
    model = trainer.env.sys.mj_model
    poses = geom_poses(model, episode)
    view = frame_episode(model, poses[0])
    if args.render:
        count = write_mp4(args.render, render_frames(model, episode, view), fps=1 / episode.dt)
        print(f"wrote {args.render} ({count} frames, {1 / episode.dt:.4g} fps)")
    if args.html or args.serve:
        title = f"{config.env} · {config.algo} · seed {config.seed}"
        subtitle = (f"{run.path.name}: episode 0 of the final policy, return "
                    f"{episode.rewards.sum():.2f} in {episode.length} steps")
        page = viewer_page(viewer_scene(model, episode, poses, view, title, subtitle))
        if args.html:
            args.html.write_bytes(page)
            print(f"wrote {args.html} (open it in a browser; it needs no network)")
        if args.serve:
            serve_page(page, args.port)
    return 0


def main(argv: Optional[List[str]] = None, prog: str = PROG) -> int:
    """``prog``: the program the user typed, for its usage and error lines."""
    argv = sys.argv[1:] if argv is None else list(argv)
    return run_entry(prog, lambda: run_inspect(parse_args(argv, prog)))
