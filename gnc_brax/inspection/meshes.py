"""Triangle meshes of MuJoCo's geom primitives (and its mesh geoms) for the HTML viewer, each
in the geom's own frame, wound outward."""
import numpy as np

from gnc_brax.inspection.scene import geom_type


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

