"""Terrain: cambered roads, kerbs, raised walkways, grass verges, a world grade and lane paint.

A :class:`Terrain` is a height function ``z = height(x, y)`` (exact, vehicles are placed on it) and
a triangle mesh of it for the ray caster.  The mesh is a rectilinear heightfield whose grid lines
include every kink of ``height``: road centrelines (the crown), road edges and edges +- 1 cm (the
kerb is a 1 cm wide, near-vertical step), the walkway / grass border.  Each cell takes the diagonal
that reproduces ``height`` at its centre, so the kinks inside a junction (along its diagonals) are
exact as well.  Rules (all heights in metres, world frame):

- road surface: ``grade * x - camber * |lateral offset from the centreline|``; where roads overlap
  (a junction) the max over the roads that contain the point, so there is no step inside it;
  in a ``lot`` the roads are flat (no camber): one parking surface with no kerbs between them;
- walkway (within ``walkway_width`` of the nearest road, Chebyshev distance): the nearest road's
  edge height + ``kerb_height``; it follows the world grade, so the kerb is exactly
  ``kerb_height`` at every road edge;
- grass verge beyond: the walkway's outer height + ``verge_slope`` * distance past the walkway.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coff.sim.materials import material_code
from coff.sim.mesh import GROUND, Mesh

KERB_FACE = 0.01  # width of the kerb step cell (m)
PAINT_LIFT = 0.005  # lane paint above the surface (m)
PAINT_WIDTH = 0.13
DASH_ON, DASH_OFF = 3.0, 6.0


@dataclass
class Road:
    """An axis-aligned carriageway."""

    centre: tuple[float, float]
    axis: str  # "x" or "y": the direction the road runs
    length: float
    half_width: float
    lane_marks: tuple[float, ...] = ()  # lateral offsets of dashed lane lines
    solid_marks: tuple[float, ...] = ()  # lateral offsets of continuous lines
    camber: float = 0.02  # cross-fall from the crown towards both edges

    def __post_init__(self):
        if self.axis not in ("x", "y"):
            raise ValueError(f"Road.axis must be 'x' or 'y', not {self.axis!r}")
        if self.length <= 0 or self.half_width <= 0:
            raise ValueError("Road: length and half_width must be > 0")

    def local(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(along, lateral) offsets from the centre."""
        dx, dy = np.asarray(x, dtype=np.float64) - self.centre[0], np.asarray(y, dtype=np.float64) - self.centre[1]
        return (dx, dy) if self.axis == "x" else (dy, dx)

    def contains(self, x, y) -> np.ndarray:
        s, t = self.local(x, y)
        return (np.abs(s) <= self.length / 2) & (np.abs(t) <= self.half_width)

    def distance(self, x, y) -> np.ndarray:
        """Chebyshev distance to the carriageway (0 inside)."""
        s, t = self.local(x, y)
        return np.maximum(np.maximum(np.abs(s) - self.length / 2, np.abs(t) - self.half_width), 0.0)


@dataclass
class Terrain:
    """Roads, kerbs, walkways and verges over a world grade (see the module docstring)."""

    roads: list[Road] = field(default_factory=list)
    kerb_height: float = 0.15
    walkway_width: float = 3.0
    grade: float = 0.0  # longitudinal slope along world x
    verge_slope: float = 0.0  # grass rises (> 0) or falls (< 0) away from the walkway
    lot: bool = False  # roads form one flat parking surface
    open_material: str = "grass"  # beyond the walkways

    def __post_init__(self):
        if not 0.0 <= self.kerb_height <= 0.3:
            raise ValueError("Terrain.kerb_height must be in [0, 0.3] m")
        if self.walkway_width < 0:
            raise ValueError("Terrain.walkway_width must be >= 0")
        material_code(self.open_material)

    @classmethod
    def flat(cls, material: str = "asphalt") -> "Terrain":
        """A plain z = 0 plane (the old ground)."""
        return cls(roads=[], kerb_height=0.0, walkway_width=0.0, open_material=material)

    def _camber(self, road: Road) -> float:
        return 0.0 if self.lot else road.camber

    # ------------------------------------------------------------------ heights

    def _classify(self, x, y):
        """(z, kind) with kind 0 = road, 1 = walkway, 2 = open ground, for flat arrays x, y."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        base = self.grade * x
        if not self.roads:
            return base.copy(), np.full(x.shape, 2)
        on_road = np.zeros(x.shape, dtype=bool)
        road_z = np.full(x.shape, -np.inf)
        dist = np.empty((len(self.roads),) + x.shape)
        walk = np.empty_like(dist)
        for k, road in enumerate(self.roads):
            s, t = road.local(x, y)
            c = self._camber(road)
            inside = road.contains(x, y)
            road_z = np.where(inside, np.maximum(road_z, base - c * np.abs(t)), road_z)
            on_road |= inside
            dist[k] = road.distance(x, y)
            walk[k] = base - c * np.minimum(np.abs(t), road.half_width) + self.kerb_height
        nearest = dist.min(0)
        walk_z = np.where(dist <= nearest + 1e-9, walk, -np.inf).max(0)
        beyond = np.maximum(nearest - self.walkway_width, 0.0)
        z = np.where(on_road, road_z, walk_z + self.verge_slope * beyond)
        kind = np.where(on_road, 0, np.where(nearest <= self.walkway_width, 1, 2))
        return z, kind

    def height(self, x, y) -> np.ndarray:
        """Ground height at (x, y) (arrays broadcast together)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        return self._classify(x, y)[0]

    def surface(self, x, y) -> np.ndarray:
        """0 = road, 1 = walkway, 2 = open ground (grass) at (x, y)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        return self._classify(x, y)[1]

    # ------------------------------------------------------------------ mesh

    def _offsets(self, road: Road, cell: float) -> np.ndarray:
        """Lateral grid offsets of a road: centred cells, the edges +- KERB_FACE, the walkway border."""
        def core(hw):
            k = np.arange(1, int(np.ceil(hw / cell)))
            inner = k * cell
            inner = inner[inner < hw - KERB_FACE - 1e-6]
            return np.concatenate([[0.0], inner, [hw - KERB_FACE, hw]])

        own = core(road.half_width)
        # crossing roads share offsets inside the junction so its cells are square around the kinks
        for other in self.roads:
            if other.axis != road.axis:
                o = core(other.half_width)
                own = np.concatenate([own, o[o <= road.half_width]])
        own = np.concatenate([own, [road.half_width + KERB_FACE]])
        if self.walkway_width > 0:
            own = np.concatenate([own, [road.half_width + self.walkway_width]])
        return np.concatenate([own, -own])

    def _lines(self, lo: float, hi: float, cell: float, axis: str) -> np.ndarray:
        """Grid lines along one world axis over [lo, hi]."""
        uniform = np.arange(np.ceil(lo / cell) * cell, hi, cell)
        keep = np.ones(len(uniform), dtype=bool)
        extra = [np.array([lo, hi])]
        for road in self.roads:
            c = road.centre[0] if axis == "x" else road.centre[1]
            if road.axis != axis:  # the road's width lies along this axis
                keep &= np.abs(uniform - c) >= road.half_width + KERB_FACE
                extra.append(c + self._offsets(road, cell))
            else:  # its ends
                e = road.length / 2
                ends = [e - KERB_FACE, e, e + KERB_FACE] + ([e + self.walkway_width] if self.walkway_width > 0 else [])
                extra.append(c + np.array(ends + [-v for v in ends]))
        lines = np.concatenate([uniform[keep]] + extra)
        lines = np.unique(np.round(lines[(lines >= lo) & (lines <= hi)], 6))
        return lines[np.concatenate([[True], np.diff(lines) > 1e-4])]

    def mesh(self, x_range, y_range, cell: float = 1.0, paint: bool = True) -> Mesh:
        """The ground over ``x_range`` x ``y_range`` as a heightfield mesh (owner GROUND), lane paint on top."""
        if cell <= 0:
            raise ValueError("Terrain.mesh: cell must be > 0")
        xs = self._lines(float(x_range[0]), float(x_range[1]), cell, "x")
        ys = self._lines(float(y_range[0]), float(y_range[1]), cell, "y")
        nx, ny = len(xs), len(ys)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        gz = self.height(gx, gy)
        vertices = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
        idx = np.arange(nx * ny).reshape(nx, ny)
        v00, v10, v01, v11 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
        cx = ((xs[:-1] + xs[1:]) / 2)[:, None] + 0 * ys[:-1][None]
        cy = ((ys[:-1] + ys[1:]) / 2)[None] + 0 * xs[:-1][:, None]
        zc = self.height(cx, cy).ravel()
        z = gz.ravel()
        main = np.abs((z[v00] + z[v11]) / 2 - zc) <= np.abs((z[v10] + z[v01]) / 2 - zc)
        faces = np.concatenate([
            np.where(main[:, None], np.column_stack([v00, v10, v11]), np.column_stack([v00, v10, v01])),
            np.where(main[:, None], np.column_stack([v00, v11, v01]), np.column_stack([v10, v11, v01]))])
        centroid = vertices[faces].mean(1)
        kind = self.surface(centroid[:, 0], centroid[:, 1])
        codes = np.array([material_code("asphalt"), material_code("concrete"), material_code(self.open_material)])
        ground = Mesh(vertices, faces, codes[kind], GROUND)
        if not paint:
            return ground
        return Mesh.concat([ground, self.paint_mesh(x_range, y_range)])

    # ------------------------------------------------------------------ lane paint

    def _free_spans(self, road: Road, offset: float) -> list[tuple[float, float]]:
        """Spans of arc length of a mark line that lie in no other road (paint stops at junctions)."""
        spans = [(-road.length / 2, road.length / 2)]
        if self.lot:
            return spans
        along = 0 if road.axis == "x" else 1
        for other in self.roads:
            if other is road:
                continue
            # the mark line's lateral world coordinate, and the other road's centre along this road
            lateral = road.centre[1 - along] + offset
            c_along = other.centre[along] - road.centre[along]
            if other.axis == road.axis:  # parallel: overlaps over a stretch when laterally inside
                if abs(lateral - other.centre[1 - along]) > other.half_width:
                    continue
                lo, hi = c_along - other.length / 2, c_along + other.length / 2
            else:  # crossing: the junction
                if abs(lateral - other.centre[1 - along]) > other.length / 2:
                    continue
                lo, hi = c_along - other.half_width, c_along + other.half_width
            cut = []
            for a, b in spans:
                if a < lo:
                    cut.append((a, min(b, lo)))
                if b > hi:
                    cut.append((max(a, hi), b))
            spans = [(a, b) for a, b in cut if b - a > 1e-6]
        return spans

    def paint_mesh(self, x_range=None, y_range=None) -> Mesh:
        """Lane paint: dashed (3 m on, 6 m off) and solid lines, 5 mm above the surface."""
        code = material_code("lane_paint")
        quads = []
        for road in self.roads:
            marks = [(o, False) for o in road.lane_marks] + [(o, True) for o in road.solid_marks]
            for offset, solid in marks:
                t0, t1 = offset - PAINT_WIDTH / 2, offset + PAINT_WIDTH / 2
                t0, t1 = max(t0, -road.half_width), min(t1, road.half_width)
                if t1 <= t0:
                    continue
                cuts = [t0, 0.0, t1] if t0 < 0.0 < t1 else [t0, t1]  # split at the crown
                for a, b in self._free_spans(road, offset):
                    if solid:
                        pieces = [(a, b)]
                    else:
                        start = -road.length / 2  # dashes anchored at the road's start
                        k = np.arange(np.floor((a - start) / (DASH_ON + DASH_OFF)),
                                      np.ceil((b - start) / (DASH_ON + DASH_OFF)) + 1)
                        on0 = start + k * (DASH_ON + DASH_OFF)
                        pieces = [(max(s0, a), min(s0 + DASH_ON, b)) for s0 in on0]
                        pieces = [(p, q) for p, q in pieces if q - p > 0.05]
                    for s0, s1 in pieces:
                        for u0, u1 in zip(cuts[:-1], cuts[1:]):
                            quads.append((road, s0, s1, u0, u1))
        if not quads:
            return Mesh()
        corners = []
        for road, s0, s1, u0, u1 in quads:
            # counter-clockwise seen from above, in world coordinates
            loc = [(s0, u0), (s1, u0), (s1, u1), (s0, u1)]
            if road.axis == "x":
                pts = [(road.centre[0] + s, road.centre[1] + u) for s, u in loc]
            else:
                pts = [(road.centre[0] + u, road.centre[1] + s) for s, u in loc]
                pts = pts[::-1]  # swapping axes mirrors the winding
            corners.append(pts)
        corners = np.array(corners)  # (Q, 4, 2)
        if x_range is not None and y_range is not None:
            corners[..., 0] = np.clip(corners[..., 0], x_range[0], x_range[1])
            corners[..., 1] = np.clip(corners[..., 1], y_range[0], y_range[1])
        # heights just inside each corner (the paint strip lies in one plane of the surface)
        mid = corners.mean(1, keepdims=True)
        probe = corners + 1e-6 * np.sign(mid - corners)
        z = self.height(probe[..., 0], probe[..., 1]) + PAINT_LIFT
        vertices = np.concatenate([corners, z[..., None]], axis=-1).reshape(-1, 3)
        base = 4 * np.arange(len(corners))
        faces = np.concatenate([np.column_stack([base, base + 1, base + 2]), np.column_stack([base, base + 2, base + 3])])
        keep = np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                       vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1) > 1e-9
        return Mesh(vertices, faces[keep], code, GROUND)
