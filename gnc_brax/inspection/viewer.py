"""The HTML viewer: one file, geometry and trajectory inside, drawn on a 2D canvas (no WebGL, no
three.js, nothing fetched), so it opens offline from disk or from --serve.

The page (HTML, CSS, JS) is ``viewer.html`` beside this module, package data read at run time;
the scene's JSON takes the place of its SCENE_PLACEHOLDER.
"""
import http.server
import importlib.resources
import json
import math
import threading

import numpy as np

from gnc_brax.run import interrupts
from gnc_brax.inspection.episodes import Episode
from gnc_brax.inspection.meshes import geom_mesh
from gnc_brax.inspection.run import InspectError
from gnc_brax.inspection.scene import View, geom_rgba, geom_type, visible_geoms

PAGE = "viewer.html"  # shipped by [tool.setuptools.package-data] in pyproject.toml
SCENE_PLACEHOLDER = "__SCENE_JSON__"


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


def page_template() -> str:
    """viewer.html as installed with the package."""
    return importlib.resources.files(__package__).joinpath(PAGE).read_text(encoding="utf-8")


def viewer_page(scene: dict) -> bytes:
    data = json.dumps(scene, separators=(",", ":"), allow_nan=False)
    # JSON inside a <script> element: with <, > and & as JSON escapes no text in the data (a
    # run named "</script>" or "<!--<script>") can close or comment out the element.
    data = data.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return page_template().replace(SCENE_PLACEHOLDER, data).encode()


IDLE_S = 10.0  # seconds an idle connection may hold its thread


def page_server(page: bytes, port: int) -> http.server.ThreadingHTTPServer:
    """A server of the page on 127.0.0.1 only, answering only requests that name this host as
    127.0.0.1 or localhost (a page elsewhere that rebinds its own DNS name to 127.0.0.1 gets
    403); an idle connection is closed after ``IDLE_S``."""

    class Handler(http.server.BaseHTTPRequestHandler):
        timeout = IDLE_S

        def do_GET(self):
            host = (self.headers.get("Host") or "").rsplit(":", 1)[0]
            if host not in ("127.0.0.1", "localhost"):
                self.send_error(403)
                return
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
    server.daemon_threads = True  # a connection left open never holds up Ctrl-C
    return server


def serve_page(page: bytes, port: int) -> None:
    """Serves the page (``page_server``) until Ctrl-C."""
    server = page_server(page, port)
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    print(f"serving the episode viewer at {url} (Ctrl-C to stop)", flush=True)
    def stop(signum):  # from the signal watcher: serve_forever's own thread can't shut it down
        threading.Thread(target=server.shutdown, daemon=True).start()

    try:
        with interrupts.deferred(stop, lambda: "the viewer is stopped", "stopping the viewer"):
            server.serve_forever()
    except KeyboardInterrupt:  # a library caller, without the command's guard
        pass
    finally:
        server.server_close()
