"""Turn a layout (roads, vehicles, occluder specs, clutter strips) into the meshes a LiDAR sees.

The layout decides where the traffic is; this module dresses it with a :class:`SceneStyle`:
terrain with camber and kerbs, façades, trees, and clutter along the walkway strips -- street
furniture, hedges, bushes, fences, parked bicycles, pedestrians and cyclists (who move, and are
not ground truth: coff detects vehicles).  Parked vehicles join the static mesh; the traffic and
the people are meshed at whatever time a sweep sector asks for.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coff.sim import buildings, props
from coff.sim.actors import StaticBuilder, Vehicle, movers_velocity, vehicles_mesh
from coff.sim.materials import material_code
from coff.sim.mesh import GROUND, PERSON, Mesh, box, cylinder, ellipsoid
from coff.sim.raycast import World
from coff.sim.style import SceneStyle
from coff.sim.terrain import Road, Terrain

TERRAIN_MARGIN = 20.0  # terrain beyond the roads' ends and the buildings (m)


@dataclass
class Strip:
    """A band where clutter may stand: from ``p0`` to ``p1`` (ground x, y), ``width`` across."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    width: float
    kind: str = "walkway"  # walkway | planting | edge

    def frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(start, unit direction, length)."""
        p0, p1 = np.asarray(self.p0, dtype=np.float64), np.asarray(self.p1, dtype=np.float64)
        length = float(np.linalg.norm(p1 - p0))
        return p0, (p1 - p0) / max(length, 1e-9), length


@dataclass
class Walker:
    """A pedestrian or cyclist moving at constant speed (its mesh in its own frame, owner PERSON)."""

    mesh: Mesh
    x: float
    y: float
    yaw: float
    speed: float

    def state(self, t: float) -> tuple[float, float, float, float]:
        return self.x + self.speed * t * np.cos(self.yaw), self.y + self.speed * t * np.sin(self.yaw), self.yaw, \
            self.speed


@dataclass
class Dressing:
    """What :func:`dress` adds to a layout."""

    terrain: Terrain
    static: Mesh
    walkers: list[Walker] = field(default_factory=list)


def terrain_for(roads: list[Road], style: SceneStyle, lot: bool) -> Terrain:
    if not style.realistic or not roads:
        return Terrain.flat()
    cambered = [Road(r.centre, r.axis, r.length, r.half_width, r.lane_marks, r.solid_marks, style.camber)
                for r in roads]
    return Terrain(roads=cambered, kerb_height=style.kerb_height, walkway_width=3.0, grade=style.grade,
                   verge_slope=style.verge_slope, lot=lot)


def _extent(roads: list[Road], builder: StaticBuilder) -> tuple[tuple[float, float], tuple[float, float]]:
    xs, ys = [0.0], [0.0]
    for r in roads:
        half = (r.length / 2, r.half_width) if r.axis == "x" else (r.half_width, r.length / 2)
        xs += [r.centre[0] - half[0], r.centre[0] + half[0]]
        ys += [r.centre[1] - half[1], r.centre[1] + half[1]]
    for x0, y0, x1, y1, _ in builder.buildings:
        xs += [x0, x1]
        ys += [y0, y1]
    m = TERRAIN_MARGIN
    return (min(xs) - m, max(xs) + m), (min(ys) - m, max(ys) + m)


def _occluders(rng, builder: StaticBuilder, terrain: Terrain, realistic: bool) -> list[Mesh]:
    """The layout's buildings, walls, poles and trees, detailed (realistic) or plain (clean)."""
    h = terrain.height
    parts = []
    for x0, y0, x1, y1, height in builder.buildings:
        z = float(np.min(h(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))))
        detailed = realistic and min(x1 - x0, y1 - y0) >= 6.0 and height >= 4.0  # a kiosk stays a block
        parts.append(buildings.facade_building(rng, x0, y0, x1, y1, height, base_z=z) if detailed else
                     box((x1 - x0, y1 - y0, height), ((x0 + x1) / 2, (y0 + y1) / 2, z + height / 2),
                         material=material_code("facade")))
    for x0, y0, x1, y1, height, thickness in builder.walls:
        z = float(h(np.array((x0 + x1) / 2), np.array((y0 + y1) / 2)))
        parts.append(buildings.wall((x0, y0), (x1, y1), height, thickness, base_z=z))
    for x, y, height, radius in builder.poles:
        z = float(h(np.array(x), np.array(y)))
        parts.append(props.lamp_post(rng, x, y, z, height) if realistic else
                     cylinder((x, y, z), (x, y, z + height), radius, material=material_code("pole")))
    for x, y, scale in builder.trees:
        z = float(h(np.array(x), np.array(y)))
        parts.append(props.tree(rng, x, y, z, scale) if realistic else _clean_tree(x, y, z, scale))
    return parts


def _clean_tree(x: float, y: float, z: float, scale: float) -> Mesh:
    """The first simulator's tree: a trunk under a smooth spheroid canopy."""
    top = z + 3.6 * scale
    return Mesh.concat([cylinder((x, y, z), (x, y, top), 0.2 * scale, material=material_code("bark")),
                        ellipsoid((x, y, top + 1.6 * scale), (2.2 * scale, 2.2 * scale, 1.9 * scale), segments=16,
                                  rings=8, material=material_code("foliage"))])


_ITEMS = ("pedestrian", "bicycle", "sign", "bollard", "bin", "bush", "hedge", "railing", "fence", "cyclist")
_WEIGHTS = np.array([3.0, 2.0, 1.2, 1.5, 0.8, 2.5, 2.5, 1.0, 0.8, 1.0])
MEAN_GAP = 4.0  # metres between items along a strip at clutter 1 (a busy city street)


def _distance_to_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def _strip_clutter(rng, strip: Strip, terrain: Terrain, style: SceneStyle, taken: np.ndarray):
    """Items along one strip, keeping 1.2 m from every tree and pole; (static parts, walkers)."""
    p0, u, length = strip.frame()
    n = np.array([-u[1], u[0]])
    yaw = float(np.arctan2(u[1], u[0]))
    static, walkers = [], []
    weights = _WEIGHTS * np.array([style.pedestrians / 3.0] + [1.0] * 8 + [style.cyclists])
    s = float(rng.uniform(0, 8))
    while s < length:
        item = _ITEMS[int(rng.choice(len(_ITEMS), p=weights / weights.sum()))]
        side = float(rng.uniform(-0.5, 0.5)) * strip.width
        span = float(rng.uniform(3.0, 12.0)) if item in ("hedge", "railing", "fence") else 0.0
        if span:  # lines run along the strip's edge
            side = np.sign(side or 1.0) * 0.45 * strip.width
        a = p0 + s * u + side * n
        x, y = a + 0.5 * span * u
        s += span + float(rng.exponential(MEAN_GAP / max(style.clutter, 1e-3)))
        if len(taken) and _distance_to_segment(taken, a, a + span * u).min() < 1.2:
            continue  # keep clear of the layout's trees and poles
        z = float(terrain.height(np.array(x), np.array(y)))
        heading = yaw + (np.pi if rng.random() < 0.5 else 0.0)
        if item in ("pedestrian", "cyclist"):
            speed = float(rng.uniform(0.8, 1.6) if item == "pedestrian" else rng.uniform(3.0, 6.0))
            speed = 0.0 if item == "pedestrian" and rng.random() < 0.4 else speed
            mesh = getattr(props, item)(rng, 0.0, 0.0, 0.0, 0.0)  # placed on the terrain per time
            walkers.append(Walker(mesh.with_owner(PERSON), float(x), float(y), heading, speed))
        elif span:
            b = a + span * u
            static.append(props.hedge(rng, a, b, float(rng.uniform(0.8, 1.8)), float(rng.uniform(0.6, 1.2)), z)
                          if item == "hedge" else getattr(buildings, item)(rng, a, b, float(rng.uniform(0.9, 1.3)),
                                                                           base_z=z))
        elif item == "bush":
            static.append(props.bush(rng, x, y, z, float(rng.uniform(0.4, 1.2))))
        elif item in ("sign", "bicycle"):
            static.append(getattr(props, item)(rng, x, y, z, heading + (np.pi / 2 if item == "bicycle" else 0.0)))
        else:
            static.append(getattr(props, item)(rng, x, y, z))
    return static, walkers


def dress(rng: np.random.Generator, roads: list[Road], builder: StaticBuilder, strips: list[Strip],
          parked: list[Vehicle], style: SceneStyle, lot: bool = False) -> Dressing:
    """Terrain, occluders, parked vehicles and (realistic style) clutter of one scene."""
    terrain = terrain_for(roads, style, lot)
    x_range, y_range = _extent(roads, builder)
    parts = [terrain.mesh(x_range, y_range, cell=1.0) if style.realistic else
             box((x_range[1] - x_range[0], y_range[1] - y_range[0], 1.0),
                 ((x_range[0] + x_range[1]) / 2, (y_range[0] + y_range[1]) / 2, -0.5),
                 material=material_code("asphalt"), owner=GROUND)]
    parts += _occluders(rng, builder, terrain, style.realistic)
    parts.append(vehicles_mesh(parked, 0.0, ground_z(terrain, parked, 0.0)))
    walkers: list[Walker] = []
    if style.realistic:
        taken = np.array([(x, y) for x, y, *_ in builder.trees + builder.poles]).reshape(-1, 2)
        for strip in strips:
            static, moving = _strip_clutter(rng, strip, terrain, style, taken)
            parts += static
            walkers += moving
    return Dressing(terrain, Mesh.concat(parts), walkers)


def ground_z(terrain: Terrain, movers: list, t: float) -> np.ndarray:
    """Ground height under each mover at time ``t``."""
    if not movers:
        return np.zeros(0)
    x, y = np.array([m.state(t)[:2] for m in movers]).T
    return terrain.height(x, y)


def make_world(dressing: Dressing, traffic: list[Vehicle], style: SceneStyle, agents: list[Vehicle],
               reach: float) -> World:
    """The :class:`World` of a dressed scene: static mesh + traffic and people at any time.

    Movers farther than ``reach`` from every agent are left out: no LiDAR ray gets to them.
    """
    terrain = dressing.terrain
    everyone = list(traffic) + list(dressing.walkers)

    def moving(t: float) -> tuple[Mesh, np.ndarray]:
        xy = np.array([m.state(t)[:2] for m in everyone]).reshape(-1, 2)
        centres = np.array([a.state(t)[:2] for a in agents]).reshape(-1, 2)
        near = np.min(np.linalg.norm(xy[:, None] - centres[None], axis=-1), axis=1) <= reach
        movers = [m for m, keep in zip(everyone, near) if keep]
        return vehicles_mesh(movers, t, ground_z(terrain, movers, t)), movers_velocity(movers, t)

    return World(static=dressing.static, moving=moving, reflectivity=style.reflectivity)


__all__ = ["Strip", "Walker", "Dressing", "dress", "make_world", "ground_z", "terrain_for"]
