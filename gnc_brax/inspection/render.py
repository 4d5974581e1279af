"""The episode as an MP4: MuJoCo's offscreen renderer through EGL or OSMesa, chosen before
MuJoCo is imported, and H.264 through imageio-ffmpeg's ffmpeg."""
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from gnc_brax.inspection.episodes import Episode
from gnc_brax.inspection.run import InspectError
from gnc_brax.inspection.scene import View

VIDEO_SIZE = (640, 480)  # width, height
# Tried in this order when MUJOCO_GL is unset: EGL is the GPU's driver on a GPU machine and
# Mesa's software rasterizer elsewhere; OSMesa is Mesa's software-only fallback.
GL_BACKENDS = ("egl", "osmesa")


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

