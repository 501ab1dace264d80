"""Triangle meshes: the one scene representation the LiDAR is ray-cast against.

A :class:`Mesh` is vertices + triangles, and per triangle a material code
(:mod:`coff.sim.materials`) and an owner: a vehicle id (>= 0), ``STATIC`` (-1) for everything that
does not move, ``GROUND`` (-2) for the terrain, ``PERSON`` (-3) for pedestrians and cyclists (not
ground truth: coff detects vehicles).  Frames follow docs/conventions.md: x forward, y left, z up,
yaw counter-clockwise from +x.  Triangles are wound counter-clockwise seen from outside, so the
normal ``(b - a) x (c - a)`` points out.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATIC = -1
GROUND = -2
PERSON = -3


def _f64(shape_cols: int):
    return field(default_factory=lambda: np.zeros((0, shape_cols)))


def _i64():
    return field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass
class Mesh:
    """Triangles with a material and an owner each."""

    vertices: np.ndarray = _f64(3)  # (V, 3) float64
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))  # (F, 3) vertex indices
    material: np.ndarray = _i64()  # (F,) material codes
    owner: np.ndarray = _i64()  # (F,) owner ids

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        n = len(self.faces)
        self.material = np.broadcast_to(np.asarray(self.material, dtype=np.int64), (n,)).copy()
        self.owner = np.broadcast_to(np.asarray(self.owner, dtype=np.int64), (n,)).copy()
        if n and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("Mesh: a face refers to a vertex that does not exist")

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) corner coordinates."""
        return self.vertices[self.faces]

    def normals(self) -> np.ndarray:
        """(F, 3) unit outward normals (zero for degenerate triangles)."""
        t = self.triangles()
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners of the axis-aligned bounding box."""
        if len(self.vertices) == 0:
            raise ValueError("Mesh.bounds: the mesh is empty")
        return self.vertices.min(0), self.vertices.max(0)

    def transformed(self, yaw: float = 0.0, translation=(0.0, 0.0, 0.0)) -> "Mesh":
        """The mesh turned by ``yaw`` about +z, then moved by ``translation``."""
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Mesh(self.vertices @ R.T + np.asarray(translation, dtype=np.float64), self.faces, self.material,
                    self.owner)

    def with_owner(self, owner: int) -> "Mesh":
        return Mesh(self.vertices, self.faces, self.material, np.full(self.n_faces, owner))

    @staticmethod
    def concat(parts: list["Mesh"]) -> "Mesh":
        """All parts as one mesh."""
        parts = [p for p in parts if p.n_faces]
        if not parts:
            return Mesh()
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(np.concatenate([p.vertices for p in parts]),
                    np.concatenate([p.faces + o for p, o in zip(parts, offsets)]),
                    np.concatenate([p.material for p in parts]), np.concatenate([p.owner for p in parts]))


_BOX_FACES = np.array([  # corners indexed by bits (x, y, z): 0 = low, 1 = high
    [0, 2, 3], [0, 3, 1],  # -x
    [4, 5, 7], [4, 7, 6],  # +x
    [0, 1, 5], [0, 5, 4],  # -y
    [2, 6, 7], [2, 7, 3],  # +y
    [0, 4, 6], [0, 6, 2],  # -z
    [1, 3, 7], [1, 7, 5],  # +z
])
_BOX_FACES = _BOX_FACES[:, ::-1].copy()  # listed clockwise above; outward normals need the reverse
_BOX_CORNERS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64) - 0.5


def box(size, centre=(0.0, 0.0, 0.0), yaw: float = 0.0, material: int = 0, owner: int = STATIC) -> Mesh:
    """An oriented box (12 triangles): ``size`` (l, w, h) along its own x, y, z."""
    vertices = _BOX_CORNERS * np.asarray(size, dtype=np.float64)
    return Mesh(vertices, _BOX_FACES, material, owner).transformed(yaw, centre)


def cylinder(p0, p1, radius: float, segments: int = 12, material: int = 0, owner: int = STATIC,
             caps: bool = True) -> Mesh:
    """A cylinder of ``radius`` from point ``p0`` to ``p1`` (any axis), ``segments`` sides."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    if length <= 0 or radius <= 0 or segments < 3:
        raise ValueError("cylinder: need p0 != p1, radius > 0 and segments >= 3")
    w = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    angle = np.arange(segments) * (2 * np.pi / segments)
    ring = radius * (np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v)
    vertices = np.concatenate([p0 + ring, p1 + ring, [p0, p1]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    faces = [np.column_stack([k, k1, segments + k1]), np.column_stack([k, segments + k1, segments + k])]
    if caps:
        faces += [np.column_stack([np.full(segments, 2 * segments), k1, k]),
                  np.column_stack([np.full(segments, 2 * segments + 1), segments + k, segments + k1])]
    return Mesh(vertices, np.concatenate(faces), material, owner)


def ellipsoid(centre, radii, segments: int = 12, rings: int = 6, material: int = 0, owner: int = STATIC) -> Mesh:
    """An axis-aligned ellipsoid, ``segments`` around z and ``rings`` from pole to pole."""
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]  # from the top pole down, poles apart
    phi = np.arange(segments) * (2 * np.pi / segments)
    ring = np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                     np.outer(np.cos(theta), np.ones_like(phi))], axis=-1).reshape(-1, 3)
    vertices = np.concatenate([ring, [[0, 0, 1], [0, 0, -1]]]) * np.asarray(radii, dtype=np.float64)
    vertices += np.asarray(centre, dtype=np.float64)
    top, bottom = len(ring), len(ring) + 1
    k = np.arange(segments)
    k1 = (k + 1) % segments
    faces = [np.column_stack([np.full(segments, top), k, k1]),
             np.column_stack([np.full(segments, bottom), (rings - 2) * segments + k1, (rings - 2) * segments + k])]
    for r in range(rings - 2):
        a, b = r * segments, (r + 1) * segments
        faces += [np.column_stack([a + k, b + k, b + k1]), np.column_stack([a + k, b + k1, a + k1])]
    return Mesh(vertices, np.concatenate(faces), material, owner)


def quad(corners, material: int = 0, owner: int = STATIC) -> Mesh:
    """Two triangles over four corners given counter-clockwise seen from the front."""
    return Mesh(np.asarray(corners, dtype=np.float64).reshape(4, 3), [[0, 1, 2], [0, 2, 3]], material, owner)
