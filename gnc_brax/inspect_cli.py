"""``train.py --eval RUN_DIR``: see what a run learned.

Loads a finished run's final policy and runs deterministic episodes. Without ``--seed`` and
``--episodes`` they use the key of the run's own last evaluation, so the printed return is the
one the run reported. Episode 0 of them can be rendered to MP4 with MuJoCo's offscreen renderer
(``--render``), written as a self-contained HTML viewer that needs no network (``--html``), or
that viewer served on localhost (``--serve``):

    python train.py --eval runs/point_mass-gnc-... [--episodes N] [--seed S]
        [--render episode.mp4] [--html episode.html] [--serve [--port P]]

Bad input (no such folder, not a run folder, corrupt params) is one line on stderr and exit
code 2; no OpenGL for ``--render`` is one line on stderr and exit code 1.
"""
import dataclasses
import http.server
import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Iterable, List, Optional, Tuple

import numpy as np

from gnc_brax import runlog
from gnc_brax.cli import OneLineParser, parse_int
from gnc_brax.config import ConfigError, TrainConfig, validate_config

PROG = "train.py --eval"
VIDEO_SIZE = (640, 480)  # width, height
# Tried in this order when MUJOCO_GL is unset: EGL is the GPU's driver on a GPU machine and
# Mesa's software rasterizer elsewhere; OSMesa is Mesa's software-only fallback.
GL_BACKENDS = ("egl", "osmesa")
DEFAULT_PORT = 8000


class InspectError(Exception):
    """One line for the user instead of a traceback."""

    def __init__(self, message: str, exit_code: int = 2):
        super().__init__(message)
        self.exit_code = exit_code


# ---------------------------------------------------------------------------------------------
# The run folder
# ---------------------------------------------------------------------------------------------

def code_changed(info: dict) -> str:
    """Why a re-evaluation may differ from the run's own: the commit it was trained at."""
    from gnc_brax.runner import code_version
    then, now = info.get("code") or {}, code_version()
    if not then.get("git_commit"):
        return "has the env's or the policy's code changed since the run?"
    if then["git_commit"] != now["git_commit"] or now["dirty"] or then.get("dirty"):
        return (f"trained at commit {then['git_commit'][:12]}"
                f"{' with local changes' if then.get('dirty') else ''}, evaluated at "
                f"{(now['git_commit'] or 'no commit')[:12]}"
                f"{' with local changes' if now['dirty'] else ''}")
    return "same commit: the versions or the device differ (config.json has the run's)"


@dataclasses.dataclass(frozen=True)
class Run:
    path: Path
    info: dict  # config.json
    config: TrainConfig
    metrics: List[dict]

    @property
    def last_epoch(self) -> int:
        return int(self.metrics[-1]["epoch"]) if self.metrics else self.config.num_evals


def open_run(run_dir) -> Run:
    """Cheap checks and the run's config; nothing traced or compiled yet."""
    path = Path(run_dir)
    if not path.exists():
        raise InspectError(f"no such run folder: {path}")
    if not path.is_dir():
        raise InspectError(f"{path} is not a folder")
    config_path = path / runlog.CONFIG
    if not config_path.exists():
        if (path / "runs").is_dir():
            raise InspectError(f"{path} is a sweep folder; pass one of its runs, "
                               f"e.g. {path / 'runs' / '<name>'}")
        raise InspectError(f"{path} is not a run folder (no {runlog.CONFIG})")
    try:
        info = runlog.read_json(config_path)
        values = dict(info["config"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InspectError(f"{config_path} is not a run's config ({type(e).__name__}: {e})")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:  # a run of another version of the code: its other settings still apply
        print(f"{PROG}: warning: {config_path} has settings this version does not know, "
              f"ignored: {', '.join(unknown)}", file=sys.stderr)
    try:
        config = TrainConfig(**{k: v for k, v in values.items() if k in known})
        validate_config(config)
    except (TypeError, ValueError) as e:  # ConfigError is a ValueError
        raise InspectError(f"{config_path}: {e}")
    try:
        metrics = runlog.read_metrics(path)
    except (OSError, ValueError) as e:
        raise InspectError(f"{path / runlog.METRICS} is corrupt ({type(e).__name__}: {e})")
    return Run(path=path, info=info, config=config, metrics=metrics)


def load_params(run: Run) -> dict:
    """The run's final parameters as the state dict that ``runner.final_params`` wrote (keys
    policy, critic, target_critic, normalizer, log_alpha). The one place that knows the file
    format: params.msgpack now, maybe a checkpoint later."""
    from flax import serialization
    params_path = run.path / runlog.PARAMS
    if not params_path.exists():
        finished = runlog.is_finished(run.path)
        raise InspectError(f"{run.path} has no {runlog.PARAMS}"
                           + ("" if finished else " (the run has not finished)"))
    try:
        state_dict = serialization.msgpack_restore(params_path.read_bytes())
    except Exception as e:  # msgpack raises many kinds on bad bytes
        raise InspectError(f"{params_path} is corrupt ({type(e).__name__}: {e})")
    if not isinstance(state_dict, dict):
        raise InspectError(f"{params_path} is corrupt (not a state dict)")
    return state_dict


def restore(run: Run, state_dict: dict):
    """-> (trainer, params): the env and networks of the run, and its final parameters in the
    structure of the networks (checked against them)."""
    import jax
    from flax import serialization
    from gnc_brax.config import make_hyper
    from gnc_brax.loop import make_train
    trainer = make_train(run.config)
    hyper = make_hyper(**{k: v for k, v in run.info.get("hyper", {}).items()
                          if isinstance(v, (int, float))})
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), hyper)
    template = {"policy": state.policy_params, "critic": state.critic_params,
                "target_critic": state.target_critic_params, "normalizer": state.normalizer,
                "log_alpha": state.log_alpha}
    mismatch = InspectError(f"{run.path / runlog.PARAMS} does not match the networks of the "
                            f"run's config ({run.path / runlog.CONFIG})")
    try:
        params = serialization.from_state_dict(template, state_dict)
        shapes = lambda tree: jax.tree_util.tree_map(
            lambda x: (tuple(np.shape(x)), np.dtype(x.dtype)), tree)
        if shapes(params) != shapes(template):
            raise mismatch
    except (ValueError, TypeError, KeyError, AttributeError):
        raise mismatch from None
    return trainer, params


def policy_of(trainer, params):
    """The deterministic policy ``obs -> action`` that the run's evaluations used."""
    from gnc_brax import normalizer
    norm_on = trainer.config.normalize_obs
    return lambda obs: trainer.networks.deterministic(
        params["policy"], normalizer.apply(params["normalizer"], obs, norm_on))


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------

def evaluate_policy(trainer, params, key, episodes: int) -> Tuple[np.ndarray, np.ndarray]:
    """Per-episode (returns, lengths), exactly as the run's evaluations compute them."""
    import jax
    from envs.wrappers import evaluate

    @jax.jit
    def run(params, key):
        return evaluate(trainer.env, policy_of(trainer, params), key, episodes,
                        trainer.episode_length)

    returns, lengths = jax.device_get(run(params, key))
    return np.asarray(returns), np.asarray(lengths).astype(int)


@dataclasses.dataclass(frozen=True)
class Episode:
    qpos: np.ndarray  # [length, nq]: the state after each env step
    qvel: np.ndarray
    rewards: np.ndarray  # [length]
    dt: float  # seconds per env step

    @property
    def length(self) -> int:
        return len(self.rewards)


def record_episode(trainer, params, reset_key) -> Episode:
    """One deterministic episode from ``reset_key``, as the joint positions and velocities of
    the MJX pipeline state after each step."""
    import jax
    import jax.numpy as jnp
    env, horizon = trainer.env, trainer.episode_length

    @jax.jit
    def run(params, key):
        policy = policy_of(trainer, params)

        def step(state):
            state = env.step(state, policy(state.obs))
            ps = state.pipeline_state
            return state, (ps.q, ps.qd, state.reward, state.done)

        # The first step outside the scan: envs may add info entries on their first step, and
        # a scan's carry must keep one structure.
        state, first = step(env.reset(key))
        _, rest = jax.lax.scan(lambda s, _: step(s), state, None, length=horizon - 1)
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)

    if not hasattr(jax.eval_shape(env.reset, reset_key).pipeline_state, "q"):
        raise InspectError(f"{trainer.config.env}: its state has no joint positions to show")
    qpos, qvel, rewards, done = (np.asarray(x) for x in jax.device_get(run(params, reset_key)))
    ended = np.flatnonzero(done > 0)
    length = int(ended[0]) + 1 if len(ended) else horizon
    return Episode(qpos=qpos[:length], qvel=qvel[:length], rewards=rewards[:length],
                   dt=float(env.dt))


# ---------------------------------------------------------------------------------------------
# What the episode looks like: poses, a camera that frames them, MP4
# ---------------------------------------------------------------------------------------------

def geom_type(model, g: int):
    # As the enum: a numpy int is not found by ``in`` in a tuple of mjtGeom members.
    import mujoco
    return mujoco.mjtGeom(int(model.geom_type[g]))


def visible_geoms(model) -> List[int]:
    """Geoms that MuJoCo's viewers show by default: groups 0-2, not fully transparent."""
    return [g for g in range(model.ngeom)
            if model.geom_group[g] < 3 and geom_rgba(model, g)[3] > 0]


def geom_rgba(model, g: int) -> np.ndarray:
    """The geom's colour as MuJoCo's renderer mixes it: a material's colour where the geom has
    none of its own, times the mean colour of the material's texture (a checker floor shows as
    its average grey)."""
    import mujoco
    matid = model.geom_matid[g]
    rgba = np.array(model.geom_rgba[g], np.float64)
    if matid < 0:
        return rgba
    if np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):  # MuJoCo's default: the material decides
        rgba = np.array(model.mat_rgba[matid], np.float64)
    texid = model.mat_texid[matid][int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]
    if texid >= 0 and model.tex_nchannel[texid] >= 3:
        start, channels = model.tex_adr[texid], model.tex_nchannel[texid]
        size = model.tex_width[texid] * model.tex_height[texid] * channels
        texels = np.asarray(model.tex_data[start:start + size]).reshape(-1, channels)
        rgba[:3] *= texels[:, :3].mean(0) / 255
    return rgba


def geom_poses(model, episode: Episode) -> Tuple[np.ndarray, np.ndarray]:
    """World positions [T, ngeom, 3] and orientations [T, ngeom, 4] (quaternions w, x, y, z)
    of every geom at every step."""
    import mujoco
    data = mujoco.MjData(model)
    xpos = np.empty((episode.length, model.ngeom, 3))
    xquat = np.empty((episode.length, model.ngeom, 4))
    for t in range(episode.length):
        data.qpos[:] = episode.qpos[t]
        data.qvel[:] = episode.qvel[t]
        mujoco.mj_forward(model, data)
        xpos[t] = data.geom_xpos
        for g in range(model.ngeom):
            mujoco.mju_mat2Quat(xquat[t, g], data.geom_xmat[g])
    return xpos, xquat


@dataclasses.dataclass(frozen=True)
class View:
    """A fixed camera that keeps the whole episode in the picture (MuJoCo's conventions:
    degrees, negative elevation looks down), and a reference grid under it."""
    lookat: np.ndarray
    distance: float
    ground_z: float  # the floor's height, or just below the lowest geom where there is none
    grid_half: float  # the grid spans lookat ± grid_half in x and y
    grid_spacing: float
    has_floor: bool
    azimuth: float = 90.0
    elevation: float = -45.0

    def grid_lines(self) -> List[Tuple[Tuple[float, ...], Tuple[float, ...]]]:
        x0, y0, z, h, d = *self.lookat[:2], self.ground_z, self.grid_half, self.grid_spacing
        lines = []
        for x in np.arange(math.floor((x0 - h) / d) * d, x0 + h + 1e-9, d):
            lines.append(((x, y0 - h, z), (x, y0 + h, z)))
        for y in np.arange(math.floor((y0 - h) / d) * d, y0 + h + 1e-9, d):
            lines.append(((x0 - h, y, z), (x0 + h, y, z)))
        return [tuple(tuple(round(float(c), 4) for c in p) for p in line) for line in lines]


def _nice_spacing(extent: float) -> float:
    raw = extent / 8
    power = 10 ** math.floor(math.log10(raw))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


def frame_episode(model, xpos: np.ndarray) -> View:
    """``xpos``: [T, ngeom, 3] from geom_poses."""
    import mujoco
    shown = visible_geoms(model)
    planes = [g for g in shown if geom_type(model, g) == mujoco.mjtGeom.mjGEOM_PLANE]
    moving = [g for g in shown if g not in planes]
    if moving:
        points = xpos[:, moving].reshape(-1, 3)
        reach = model.geom_rbound[moving].max()
        low, high = points.min(0) - reach, points.max(0) + reach
    else:
        low, high = -np.ones(3), np.ones(3)
    center = (low + high) / 2
    radius = max(float(np.linalg.norm(high - low)) / 2, 1e-3)
    half_fov = math.radians(model.vis.global_.fovy) / 2
    ground_z = float(xpos[0, planes[0], 2]) if planes else float(low[2])
    return View(lookat=center, distance=1.15 * radius / math.sin(half_fov), ground_z=ground_z,
                grid_half=3 * radius, grid_spacing=_nice_spacing(2 * radius),
                has_floor=bool(planes))


def choose_gl_backend() -> str:
    """MUJOCO_GL as given, else the first of GL_BACKENDS that opens an offscreen context here.

    MuJoCo and PyOpenGL fix their backend when first imported, so each candidate is tried in a
    subprocess and the choice made before this process imports MuJoCo.
    """
    given = os.environ.get("MUJOCO_GL", "").strip().lower()
    if given:
        return given
    if "mujoco" in sys.modules:  # too late: MuJoCo took its default (GLFW) when imported
        raise InspectError("--render: MuJoCo was imported before an OpenGL backend was chosen; "
                           "set MUJOCO_GL=egl (or osmesa)", exit_code=1)
    backend = available_gl_backend()
    if backend:
        os.environ["MUJOCO_GL"] = os.environ["PYOPENGL_PLATFORM"] = backend
        return backend
    raise InspectError(
        "--render: no OpenGL here: neither EGL nor OSMesa can open an offscreen context. With a "
        "GPU, install its driver's EGL; without one, Mesa's (apt-get install libegl1 "
        "libegl-mesa0 libgl1-mesa-dri, or libosmesa6 and MUJOCO_GL=osmesa)", exit_code=1)


def available_gl_backend() -> Optional[str]:
    """The MUJOCO_GL that --render would use here, or None where there is no OpenGL."""
    given = os.environ.get("MUJOCO_GL", "").strip().lower()
    for backend in [given] if given else GL_BACKENDS:
        if gl_backend_works(backend):
            return backend
    return None


def gl_backend_works(backend: str) -> bool:
    probe = ("import mujoco; r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), "
             "16, 16); r.render(); r.close()")
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                              timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def render_frames(model, episode: Episode, view: View, size=VIDEO_SIZE):
    """Yields the episode's RGB frames [height, width, 3], one per env step (one at a time: a
    long episode's frames together take gigabytes)."""
    import mujoco
    width, height = size
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    if model.nlight == 0:  # the head light alone, at MuJoCo's defaults, leaves models dim
        model.vis.headlight.ambient[:] = 0.3
        model.vis.headlight.diffuse[:] = 0.7
    backend = os.environ.get("MUJOCO_GL", "")
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # each backend fails in its own way
        raise InspectError(f"--render: MuJoCo can't open an OpenGL context with "
                           f"MUJOCO_GL={backend or '(unset)'} ({type(e).__name__}: "
                           f"{str(e).splitlines()[0] if str(e) else ''})", exit_code=1)
    # Shadows and reflections take most of a software rasterizer's time (3-4x per frame).
    plain = _software_gl()
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = view.lookat
    camera.distance, camera.azimuth, camera.elevation = view.distance, view.azimuth, view.elevation
    data = mujoco.MjData(model)
    try:
        for t in range(episode.length):
            data.qpos[:] = episode.qpos[t]
            data.qvel[:] = episode.qvel[t]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera)
            if plain:
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            if not view.has_floor:
                _add_grid(renderer.scene, view)
            yield renderer.render()
    finally:
        renderer.close()  # explicitly: OSMesa's context can't be freed at interpreter exit


def _software_gl() -> bool:
    """Whether the current OpenGL context is Mesa's or Chrome's CPU rasterizer."""
    try:
        from OpenGL import GL
        name = (GL.glGetString(GL.GL_RENDERER) or b"").lower()
    except Exception:  # no PyOpenGL or no current context: assume a GPU
        return False
    return any(word in name for word in (b"llvmpipe", b"softpipe", b"swiftshader"))


def _add_grid(scene, view: View) -> None:
    """Grid lines and the world's axes (x red, y green, z blue) into a MuJoCo scene, so that
    motion shows in a model without a floor."""
    import mujoco
    z, a = view.ground_z, view.grid_spacing
    lines = [(p, q, (0.35, 0.4, 0.5, 1.0), 1.0) for p, q in view.grid_lines()]
    lines += [((0, 0, z), end, rgba, 3.0) for end, rgba in (((a, 0, z), (0.9, 0.3, 0.3, 1.0)),
                                                             ((0, a, z), (0.3, 0.8, 0.4, 1.0)),
                                                             ((0, 0, z + a), (0.3, 0.5, 0.9, 1.0)))]
    for start, end, rgba, width in lines[:scene.maxgeom - scene.ngeom]:
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3),
                            np.eye(3).ravel(), np.asarray(rgba, np.float32))
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, width, np.asarray(start, float),
                             np.asarray(end, float))
        scene.ngeom += 1


def write_mp4(path: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """H.264 through the ffmpeg binary that the imageio-ffmpeg wheel ships; -> frames written."""
    import imageio_ffmpeg
    writer, count = None, 0
    try:
        for frame in frames:
            if writer is None:  # the first frame gives the size
                height, width = frame.shape[:2]
                writer = imageio_ffmpeg.write_frames(
                    str(path), (width, height), fps=fps, codec="libx264", macro_block_size=1,
                    ffmpeg_log_level="error")
                with warnings.catch_warnings():
                    # JAX warns on any fork; this one execs ffmpeg at once, touching no JAX state.
                    warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
                    writer.send(None)
            writer.send(np.ascontiguousarray(frame))
            count += 1
    finally:
        if writer is not None:
            writer.close()
    return count


# ---------------------------------------------------------------------------------------------
# The HTML viewer: one file, geometry and trajectory inside, drawn on a 2D canvas (no WebGL, no
# three.js, nothing fetched), so it opens offline from disk or from --serve.
# ---------------------------------------------------------------------------------------------

def _lathe(profile: np.ndarray, segments: int = 20):
    """A surface of revolution about z; ``profile`` rows are (radius, z), top to bottom."""
    vertices, rings = [], []
    for r, z in profile:
        if r < 1e-9:  # a pole: one vertex
            rings.append([len(vertices)] * segments)
            vertices.append((0.0, 0.0, z))
        else:
            phi = 2 * np.pi * np.arange(segments) / segments
            rings.append(list(range(len(vertices), len(vertices) + segments)))
            vertices.extend(zip(r * np.cos(phi), r * np.sin(phi), np.full(segments, z)))
    faces = []
    for upper, lower in zip(rings, rings[1:]):
        for j in range(segments):
            k = (j + 1) % segments
            faces += [(upper[j], lower[j], lower[k]), (upper[j], lower[k], upper[k])]
    faces = [f for f in faces if len(set(f)) == 3]
    return np.asarray(vertices), np.asarray(faces)


def _outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of a convex solid centred on the origin, wound so their normals point out (the
    viewer culls the faces that look away from the camera)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) < 0
    faces = faces.copy()
    faces[inward] = faces[inward][:, ::-1]
    return faces


def geom_mesh(model, g: int):
    """Triangles of geom ``g`` in its own frame, or None where the viewer skips the type."""
    import mujoco
    kind, size = geom_type(model, g), model.geom_size[g]
    G = mujoco.mjtGeom
    half_turn = np.linspace(0, np.pi, 11)
    if kind in (G.mjGEOM_SPHERE, G.mjGEOM_ELLIPSOID):
        v, f = _lathe(np.stack([np.sin(half_turn), np.cos(half_turn)], 1))
        v = v * (size[0] if kind == G.mjGEOM_SPHERE else size[:3])
    elif kind == G.mjGEOM_CAPSULE:
        r, h = size[0], size[1]
        top, bottom = half_turn[:6], half_turn[5:]
        v, f = _lathe(np.concatenate([np.stack([r * np.sin(top), r * np.cos(top) + h], 1),
                                      np.stack([r * np.sin(bottom), r * np.cos(bottom) - h], 1)]))
    elif kind == G.mjGEOM_CYLINDER:
        r, h = size[0], size[1]
        v, f = _lathe(np.array([[0, h], [r, h], [r, -h], [0, -h]]))
    elif kind == G.mjGEOM_BOX:
        v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size[:3]
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4),
                 (1, 5, 7, 3)]
        f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    elif kind == G.mjGEOM_MESH:
        mesh = model.geom_dataid[g]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        v = np.asarray(model.mesh_vert[start:start + count], np.float64)
        fstart, fcount = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        return v, np.asarray(model.mesh_face[fstart:fstart + fcount])  # MuJoCo winds them out
    else:
        return None
    return v, _outward(v, f)


def viewer_scene(model, episode: Episode, poses, view: View, title: str,
                 subtitle: str) -> dict:
    """Everything the page draws, as JSON-ready data; ``poses`` from geom_poses."""
    import mujoco
    xpos, xquat = poses
    geoms, shown = [], []
    for g in visible_geoms(model):
        rgba = [round(float(c), 3) for c in geom_rgba(model, g)]
        if geom_type(model, g) == mujoco.mjtGeom.mjGEOM_PLANE:
            half = [float(s) for s in model.geom_size[g][:2]]
            geoms.append({"plane": True, "rgba": rgba, "half": half if min(half) > 0 else None})
        else:
            mesh = geom_mesh(model, g)
            if mesh is None:
                continue
            geoms.append({"plane": False, "rgba": rgba,
                          "vertices": np.round(mesh[0], 4).ravel().tolist(),
                          "faces": mesh[1].astype(int).ravel().tolist()})
        shown.append(g)
    frames = np.concatenate([xpos[:, shown], xquat[:, shown]], axis=2)  # [T, geoms, 7]
    frames = np.nan_to_num(np.round(frames, 4))  # JSON has no NaN; a blown-up step shows as 0
    return {
        "title": title, "subtitle": subtitle, "dt": episode.dt,
        "rewards": [round(float(r), 5) if math.isfinite(r) else None for r in episode.rewards],
        "geoms": geoms,
        "poses": frames.reshape(len(frames), -1).tolist(),
        "camera": {"lookat": np.round(view.lookat, 4).tolist(), "distance": view.distance,
                   "azimuth": view.azimuth, "elevation": view.elevation,
                   "fovy": float(model.vis.global_.fovy)},
        "grid": {"lines": view.grid_lines(), "z": view.ground_z, "spacing": view.grid_spacing},
    }


def viewer_page(scene: dict) -> bytes:
    data = json.dumps(scene, separators=(",", ":"), allow_nan=False)
    data = data.replace("</", "<\\/")  # no text in the data can close the script element
    return _VIEWER_PAGE.replace("__SCENE_JSON__", data).encode()


def serve_page(page: bytes, port: int) -> None:
    """Serves the page on localhost only, until Ctrl-C."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            if self.path.split("?")[0] not in ("/", "/index.html"):
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *args):  # one line per request is noise here
            pass

    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
    except OSError as e:
        raise InspectError(f"--port {port}: {e.strerror or e}; pick another with --port")
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    print(f"serving the episode viewer at {url} (Ctrl-C to stop)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------

def build_parser() -> OneLineParser:
    parser = OneLineParser(prog=PROG, allow_abbrev=False,
                           description="Evaluate, render and view the final policy of a run.")
    parser.add_argument("--eval", dest="run_dir", required=True, metavar="RUN_DIR",
                        help="a finished run folder")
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
    parser.add_argument("--compile_cache", default="~/.cache/gnc_brax/xla",
                        help="persistent XLA compilation cache folder; '' turns it off")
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


def parse_args(argv: List[str]):
    try:
        args = build_parser().parse_args(argv)
    except ConfigError as e:
        raise InspectError(str(e))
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


def describe(values: np.ndarray) -> str:
    return (f"mean {np.mean(values):.4f}  std {np.std(values):.4f}  "
            f"min {np.min(values):.4f}  max {np.max(values):.4f}")


def describe_lengths(lengths: np.ndarray) -> str:
    return f"mean {np.mean(lengths):.1f}  min {np.min(lengths)}  max {np.max(lengths)}"


def run_inspect(args) -> int:
    run = open_run(args.run_dir)
    state_dict = load_params(run)
    if args.render:  # before anything imports MuJoCo
        choose_gl_backend()
    import jax
    from gnc_brax.loop import eval_key
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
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
              f"{last['eval_return']:.4f} ± {math.nan if std is None else std:.4f}"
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


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return run_inspect(parse_args(argv))
    except InspectError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


_VIEWER_PAGE = r"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>episode viewer</title>
<style>
  html, body { margin: 0; height: 100%; overflow: hidden; background: #1b2030; color: #dfe5f0;
               font: 13px system-ui, sans-serif; }
  #view { display: block; width: 100vw; height: calc(100vh - 42px); cursor: grab; }
  #view:active { cursor: grabbing; }
  #info { position: absolute; top: 8px; left: 10px; pointer-events: none; line-height: 1.45;
          padding: 6px 10px; border-radius: 6px; background: rgba(19, 23, 37, 0.72); }
  #title { font-size: 16px; font-weight: 600; }
  #hint { position: absolute; top: 8px; right: 10px; pointer-events: none; color: #aab3c5;
          padding: 6px 10px; border-radius: 6px; background: rgba(19, 23, 37, 0.72); }
  #bar { height: 42px; display: flex; align-items: center; gap: 12px; padding: 0 14px;
         box-sizing: border-box; background: #131725; }
  #scrub { flex: 1; }
  button, select { background: #283049; color: inherit; border: 1px solid #3c4766;
                   border-radius: 4px; padding: 3px 10px; font: inherit; }
  #clock { font-variant-numeric: tabular-nums; min-width: 16em; text-align: right; }
</style>
</head>
<body>
<canvas id="view"></canvas>
<div id="info"><div id="title"></div><div id="subtitle"></div></div>
<div id="hint">drag: orbit · shift-drag: pan · wheel: zoom · space: play/pause · ←/→: step</div>
<div id="bar">
  <button id="play">pause</button>
  <input id="scrub" type="range" min="0" value="0">
  <select id="speed"><option value="0.25">0.25×</option><option value="0.5">0.5×</option>
    <option value="1" selected>1×</option><option value="2">2×</option></select>
  <label><input id="follow" type="checkbox"> follow</label>
  <span id="clock"></span>
</div>
<script id="scene" type="application/json">__SCENE_JSON__</script>
<script>
"use strict";
const scene = JSON.parse(document.getElementById("scene").textContent);
const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const steps = scene.poses.length;
const returnSoFar = [];
scene.rewards.reduce((sum, r, i) => (returnSoFar[i] = sum + (r || 0)), 0);
document.getElementById("title").textContent = scene.title;
document.getElementById("subtitle").textContent = scene.subtitle;

const cam = {};
function resetCamera() {
  Object.assign(cam, { lookat: scene.camera.lookat.slice(), distance: scene.camera.distance,
                       azimuth: scene.camera.azimuth, elevation: scene.camera.elevation });
}
resetCamera();
let frame = 0, playing = true, speed = 1, follow = false, clock = 0, last = null, dirty = true;

const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                         a[0] * b[1] - a[1] * b[0]];
const unit = (a) => { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };

// q = (w, x, y, z), MuJoCo's order.
function rotate(q, v) {
  const w = q[0], x = q[1], y = q[2], z = q[3];
  const tx = 2 * (y * v[2] - z * v[1]), ty = 2 * (z * v[0] - x * v[2]), tz = 2 * (x * v[1] - y * v[0]);
  return [v[0] + w * tx + y * tz - z * ty, v[1] + w * ty + z * tx - x * tz, v[2] + w * tz + x * ty - y * tx];
}

function poseOf(f, g) {
  const p = scene.poses[f], i = 7 * g;
  return { pos: [p[i], p[i + 1], p[i + 2]], quat: [p[i + 3], p[i + 4], p[i + 5], p[i + 6]] };
}

// The centre of the moving geoms, for the follow camera.
function centreOf(f) {
  const c = [0, 0, 0]; let n = 0;
  scene.geoms.forEach((geom, g) => {
    if (geom.plane) return;
    const p = poseOf(f, g).pos; c[0] += p[0]; c[1] += p[1]; c[2] += p[2]; n++;
  });
  return n ? [c[0] / n, c[1] / n, c[2] / n] : scene.camera.lookat;
}

// MuJoCo's free camera: forward = (cos el cos az, cos el sin az, sin el), eye behind lookat.
function cameraBasis(width, height) {
  const az = cam.azimuth * Math.PI / 180, el = cam.elevation * Math.PI / 180;
  const forward = [Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el)];
  let lookat = cam.lookat;
  if (follow) {
    const c = centreOf(frame), s = scene.camera.lookat;
    lookat = [c[0] + cam.lookat[0] - s[0], c[1] + cam.lookat[1] - s[1], c[2] + cam.lookat[2] - s[2]];
  }
  const eye = [lookat[0] - cam.distance * forward[0], lookat[1] - cam.distance * forward[1],
               lookat[2] - cam.distance * forward[2]];
  const right = unit(cross(forward, [0, 0, 1]));
  const up = cross(right, forward);
  const focal = (height / 2) / Math.tan(scene.camera.fovy * Math.PI / 360);
  return { eye, forward, right, up, focal, width, height, near: cam.distance * 0.01 };
}

function toCamera(b, p) {
  const d = sub(p, b.eye);
  return [dot(d, b.right), dot(d, b.up), dot(d, b.forward)];
}

function toScreen(b, c) {
  return [b.width / 2 + b.focal * c[0] / c[2], b.height / 2 - b.focal * c[1] / c[2]];
}

// Sutherland-Hodgman against the near plane: floors and grid lines reach behind the camera.
function clipNear(poly, near) {
  const out = [];
  for (let i = 0; i < poly.length; i++) {
    const a = poly[i], b = poly[(i + 1) % poly.length];
    const ain = a[2] >= near, bin = b[2] >= near;
    if (ain) out.push(a);
    if (ain !== bin) {
      const t = (near - a[2]) / (b[2] - a[2]);
      out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), near]);
    }
  }
  return out;
}

function shade(rgba, light) {
  const k = 0.35 + 0.65 * Math.max(0, light);
  const c = (v) => Math.round(255 * Math.min(1, v * k));
  return "rgb(" + c(rgba[0]) + "," + c(rgba[1]) + "," + c(rgba[2]) + ")";
}

function fillPolygon(b, cameraPoints, style, alpha) {
  const poly = clipNear(cameraPoints, b.near);
  if (poly.length < 3) return;
  ctx.globalAlpha = alpha;
  ctx.beginPath();
  poly.forEach((c, i) => { const s = toScreen(b, c); i ? ctx.lineTo(s[0], s[1]) : ctx.moveTo(s[0], s[1]); });
  ctx.closePath();
  ctx.fillStyle = style; ctx.fill();
  ctx.strokeStyle = style; ctx.lineWidth = 0.6; ctx.stroke();  // hides seams between triangles
  ctx.globalAlpha = 1;
}

function line(b, p, q, style, width) {
  const seg = clipNear([toCamera(b, p), toCamera(b, q)], b.near);
  if (seg.length < 2) return;
  const s = toScreen(b, seg[0]), t = toScreen(b, seg[1]);
  ctx.strokeStyle = style; ctx.lineWidth = width;
  ctx.beginPath(); ctx.moveTo(s[0], s[1]); ctx.lineTo(t[0], t[1]); ctx.stroke();
}

// Floors are drawn first, under everything (a painter's sort can't order one big quad), then
// the reference grid and the world's axes: x red, y green, z blue.
function drawGround(b, lightDir) {
  scene.geoms.forEach((geom, g) => {
    if (!geom.plane) return;
    const pose = poseOf(frame, g), hx = geom.half ? geom.half[0] : 1e3, hy = geom.half ? geom.half[1] : 1e3;
    const corners = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]].map(([x, y]) => {
      const r = rotate(pose.quat, [x, y, 0]);
      return toCamera(b, [pose.pos[0] + r[0], pose.pos[1] + r[1], pose.pos[2] + r[2]]);
    });
    fillPolygon(b, corners, shade(geom.rgba, dot(rotate(pose.quat, [0, 0, 1]), lightDir)), geom.rgba[3]);
  });
  for (const [p, q] of scene.grid.lines) line(b, p, q, "rgba(200,210,230,0.28)", 1);
  const z = scene.grid.z, a = scene.grid.spacing;
  line(b, [0, 0, z], [a, 0, z], "#e05050", 2);
  line(b, [0, 0, z], [0, a, z], "#50c060", 2);
  line(b, [0, 0, z], [0, 0, z + a], "#5080e0", 2);
}

function draw() {
  const ratio = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * ratio)), h = Math.max(1, Math.round(canvas.clientHeight * ratio));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  const b = cameraBasis(w, h);
  const sky = ctx.createLinearGradient(0, 0, 0, h);
  sky.addColorStop(0, "#39435e"); sky.addColorStop(1, "#151925");
  ctx.fillStyle = sky; ctx.fillRect(0, 0, w, h);
  const lightDir = unit([-b.forward[0] * 0.6, -b.forward[1] * 0.6, 0.8 - b.forward[2] * 0.6]);
  drawGround(b, lightDir);

  const triangles = [];
  scene.geoms.forEach((geom, g) => {
    if (geom.plane) return;
    const pose = poseOf(frame, g), v = geom.vertices, world = [];
    for (let i = 0; i < v.length; i += 3) {
      const r = rotate(pose.quat, [v[i], v[i + 1], v[i + 2]]);
      world.push([pose.pos[0] + r[0], pose.pos[1] + r[1], pose.pos[2] + r[2]]);
    }
    const f = geom.faces;
    for (let i = 0; i < f.length; i += 3) {
      const a = world[f[i]], c1 = world[f[i + 1]], c2 = world[f[i + 2]];
      const normal = unit(cross(sub(c1, a), sub(c2, a)));
      if (dot(normal, sub(a, b.eye)) >= 0) continue;  // faces away from the camera
      const pts = [toCamera(b, a), toCamera(b, c1), toCamera(b, c2)];
      triangles.push({ pts, depth: (pts[0][2] + pts[1][2] + pts[2][2]) / 3,
                       style: shade(geom.rgba, dot(normal, lightDir)), alpha: geom.rgba[3] });
    }
  });
  triangles.sort((p, q) => q.depth - p.depth);  // far to near
  for (const t of triangles) fillPolygon(b, t.pts, t.style, t.alpha);

  document.getElementById("clock").textContent =
    "t " + ((frame + 1) * scene.dt).toFixed(2) + " s · step " + (frame + 1) + "/" + steps +
    " · return " + returnSoFar[frame].toFixed(2);
  document.getElementById("scrub").value = frame;
  dirty = false;
}

function tick(now) {
  if (playing && last !== null) {
    clock += (now - last) / 1000 * speed;
    const next = Math.floor(clock / scene.dt) % steps;
    if (next !== frame) { frame = next; dirty = true; }
  }
  last = now;
  if (dirty) draw();
  requestAnimationFrame(tick);
}

function setPlaying(on) {
  playing = on; clock = frame * scene.dt;
  document.getElementById("play").textContent = on ? "pause" : "play";
}
function showFrame(f) { frame = (f + steps) % steps; clock = frame * scene.dt; dirty = true; }

const scrub = document.getElementById("scrub");
scrub.max = steps - 1;
scrub.addEventListener("input", () => { setPlaying(false); showFrame(+scrub.value); });
document.getElementById("play").addEventListener("click", () => setPlaying(!playing));
document.getElementById("speed").addEventListener("change", (e) => { speed = +e.target.value; });
document.getElementById("follow").addEventListener("change", (e) => { follow = e.target.checked; dirty = true; });
window.addEventListener("resize", () => { dirty = true; });
window.addEventListener("keydown", (e) => {
  if (e.key === " ") { setPlaying(!playing); e.preventDefault(); }
  else if (e.key === "ArrowRight") { setPlaying(false); showFrame(frame + 1); }
  else if (e.key === "ArrowLeft") { setPlaying(false); showFrame(frame - 1); }
});

let drag = null;
canvas.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button !== 0 }; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const b = cameraBasis(canvas.width, canvas.height), k = cam.distance / b.focal * (window.devicePixelRatio || 1);
    for (let i = 0; i < 3; i++) cam.lookat[i] += k * (-dx * b.right[i] + dy * b.up[i]);
  } else {
    cam.azimuth -= dx * 0.4;
    cam.elevation = Math.max(-89, Math.min(89, cam.elevation + dy * 0.4));
  }
  dirty = true;
});
canvas.addEventListener("wheel", (e) => { cam.distance *= Math.exp(e.deltaY * 0.001); dirty = true; e.preventDefault(); }, { passive: false });
canvas.addEventListener("dblclick", () => { resetCamera(); dirty = true; });

draw();
requestAnimationFrame(tick);
</script>
</body>
</html>
"""

if __name__ == "__main__":
    sys.exit(main())
