"""What an episode looks like: the geoms shown, their colours and poses at every step, and a
camera that frames them all. The MP4 (``render``) and the HTML viewer (``viewer``) share it."""
import dataclasses
import math
from typing import List, Tuple

import numpy as np

from gnc_brax.inspection.episodes import Episode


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

