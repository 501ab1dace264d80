"""Vehicles (procedural meshes that move at constant speed) and the layout's static occluders.

A vehicle's shape comes from its own seed (``shape_seed``), so building its mesh never shifts the
layout's random stream, and the same scene gives the same cars whichever of them get meshed first.
The seed picks one of ``SHAPE_VARIANTS`` bodies of its type, built once per process at its kind's
middle size and scaled to the vehicle's own length, width and height: a parking lot has ~400 cars,
and building each from scratch would cost more than ray casting the frame.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from coff.geometry.conventions import wrap_angle
from coff.sim.materials import PAINTS, material_code
from coff.sim.mesh import Mesh
from coff.sim.vehicles import BODY_TYPES, sample_body, vehicle_mesh

# Size ranges (metres) per vehicle kind: length, width, overall height.
VEHICLE_SIZES = {
    "car": ((3.8, 5.2), (1.6, 2.1), (1.4, 2.0)),
    "van": ((4.8, 6.0), (1.9, 2.1), (1.9, 2.6)),
    "truck": ((6.5, 10.0), (2.3, 2.6), (3.0, 3.8)),
}
SHAPE_VARIANTS = 24  # distinct bodies per body type
PAINT_SHARES = (0.25, 0.45, 0.30)  # black, grey/silver/colours, white: world car-colour surveys


@dataclass
class Vehicle:
    """A vehicle moving at constant speed along its heading, optionally stopping after ``max_travel``."""

    vid: int
    kind: str
    x: float  # plan centre of its box at t = 0 (world)
    y: float
    yaw: float
    speed: float  # m/s along the heading
    dims: np.ndarray  # (3,) length, width, height of the GT box (mirrors stick out of it)
    body: str = "sedan"
    paint: int = 0  # material code of the body colour
    shape_seed: int = 0
    max_travel: float = np.inf  # metres; a queued car stops at the red light
    parked: bool = False
    _mesh: Mesh | None = field(default=None, init=False, repr=False)

    @property
    def size(self) -> np.ndarray:
        """(l, w, h) of its GT box."""
        return self.dims

    @property
    def mesh(self) -> Mesh:
        """The vehicle's triangles in its own frame (x forward, z = 0 on the ground), owner = vid."""
        if self._mesh is None:
            template = _template(self.body, self.kind, self.shape_seed % SHAPE_VARIANTS)
            scale = self.dims / _middle_size(self.kind)
            material = np.where(template.material == _TEMPLATE_PAINT, self.paint, template.material)
            self._mesh = Mesh(template.vertices * scale, template.faces, material, self.vid)
        return self._mesh

    def state(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, yaw, speed m/s) at time ``t`` seconds."""
        travelled = min(self.speed * t, self.max_travel)
        moving = self.speed > 0 and self.speed * t < self.max_travel
        return (self.x + travelled * np.cos(self.yaw), self.y + travelled * np.sin(self.yaw), self.yaw,
                self.speed if moving else 0.0)

    def world_box(self, t: float, ground_z: float = 0.0) -> np.ndarray:
        """(7,) world GT box at time ``t``; its bottom sits on the ground height ``ground_z``."""
        x, y, yaw, _ = self.state(t)
        return np.array([x, y, ground_z + self.dims[2] / 2, *self.dims, wrap_angle(yaw)])


_TEMPLATE_PAINT = material_code("paint_grey")


def _middle_size(kind: str) -> np.ndarray:
    return np.array([(lo + hi) / 2 for lo, hi in VEHICLE_SIZES[kind]])


@functools.lru_cache(maxsize=None)
def _template(body: str, kind: str, variant: int) -> Mesh:
    """Body ``variant`` of its type at the kind's middle size (grey paint, owner 0)."""
    l, w, h = _middle_size(kind)
    return vehicle_mesh(body, l, w, h, np.random.default_rng([variant, BODY_TYPES.index(body)]), _TEMPLATE_PAINT)


def vehicles_mesh(vehicles: list[Vehicle], t: float, ground_z: np.ndarray | None = None) -> Mesh:
    """All vehicles' meshes at time ``t`` as one world mesh (vectorised over vertices)."""
    if not vehicles:
        return Mesh()
    meshes = [v.mesh for v in vehicles]
    which = np.repeat(np.arange(len(vehicles)), [len(m.vertices) for m in meshes])
    x, y, yaw, _ = np.array([v.state(t) for v in vehicles]).T
    z = np.zeros(len(vehicles)) if ground_z is None else np.asarray(ground_z, dtype=np.float64)
    local = Mesh.concat(meshes)
    c, s = np.cos(yaw)[which], np.sin(yaw)[which]
    v = local.vertices
    world = np.column_stack([x[which] + c * v[:, 0] - s * v[:, 1], y[which] + s * v[:, 0] + c * v[:, 1],
                             z[which] + v[:, 2]])
    return Mesh(world, local.faces, local.material, local.owner)


def movers_velocity(movers: list, t: float) -> np.ndarray:
    """(F, 3) velocity of each triangle of :func:`vehicles_mesh` of the same movers."""
    if not movers:
        return np.zeros((0, 3))
    x, y, yaw, speed = np.array([m.state(t) for m in movers]).T
    per_mover = np.column_stack([speed * np.cos(yaw), speed * np.sin(yaw), np.zeros(len(movers))])
    return np.repeat(per_mover, [m.mesh.n_faces for m in movers], axis=0)


def sample_paint(rng: np.random.Generator, shares=PAINT_SHARES) -> int:
    """A body colour's material code, drawn with ``shares`` of black / grey / white."""
    return material_code(PAINTS[int(rng.choice(len(PAINTS), p=np.asarray(shares) / np.sum(shares)))])


def make_vehicle(rng: np.random.Generator, vid: int, kind: str, x: float, y: float, yaw: float,
                 speed: float = 0.0, max_height: float | None = None, parked: bool = False,
                 length: float | None = None) -> Vehicle:
    """A vehicle of random realistic size, body type and colour for its kind, centred (in plan) at (x, y)."""
    (l0, l1), (w0, w1), (h0, h1) = VEHICLE_SIZES[kind]
    length = rng.uniform(l0, l1) if length is None else length
    width = rng.uniform(w0, w1)
    height = rng.uniform(h0, min(h1, max_height) if max_height else h1)
    body = sample_body(kind, rng)
    if max_height is not None and body == "suv":
        body = "hatchback"  # agents stay below their own LiDAR
    return Vehicle(vid=vid, kind=kind, x=x, y=y, yaw=float(wrap_angle(yaw)), speed=speed,
                   dims=np.array([length, width, height]), body=body, paint=sample_paint(rng),
                   shape_seed=int(rng.integers(2 ** 62)), parked=parked)


def sample_kind(rng: np.random.Generator, p_van: float = 0.12, p_truck: float = 0.08) -> str:
    """car / van / truck with the given shares."""
    u = rng.random()
    return "van" if u < p_van else "truck" if u < p_van + p_truck else "car"


def sample_length(rng: np.random.Generator, kind: str) -> float:
    (l0, l1), _, _ = VEHICLE_SIZES[kind]
    return float(rng.uniform(l0, l1))


@dataclass
class StaticBuilder:
    """The layout's static occluders as specifications; :mod:`coff.sim.world` turns them into meshes."""

    buildings: list = field(default_factory=list)  # (x0, y0, x1, y1, height)
    walls: list = field(default_factory=list)  # (x0, y0, x1, y1, height, thickness)
    poles: list = field(default_factory=list)  # (x, y, height, radius)
    trees: list = field(default_factory=list)  # (x, y, scale)

    def building(self, x0: float, y0: float, x1: float, y1: float, height: float) -> None:
        """An axis-aligned block covering [x0, x1] x [y0, y1]."""
        self.buildings.append((min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1), height))

    def wall(self, x0: float, y0: float, x1: float, y1: float, height: float, thickness: float = 0.3) -> None:
        """A thin wall from (x0, y0) to (x1, y1)."""
        self.walls.append((x0, y0, x1, y1, height, thickness))

    def pole(self, x: float, y: float, height: float, radius: float = 0.12) -> None:
        self.poles.append((x, y, height, radius))

    def tree(self, rng: np.random.Generator, x: float, y: float, scale: float = 1.0) -> None:
        """A tree of size ``scale``; ``rng`` is the layout's stream (kept for the layouts' call sites)."""
        self.trees.append((x, y, scale))
