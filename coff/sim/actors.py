"""Vehicles made of body + cabin boxes, and the static occluders: buildings, walls, trees, poles."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coff.geometry.conventions import wrap_angle
from coff.sim.raycast import STATIC, SURFACE, Geometry

# Size ranges (metres) per vehicle kind: length, width, overall height.
VEHICLE_SIZES = {
    "car": ((3.8, 5.2), (1.6, 2.1), (1.4, 2.0)),
    "van": ((4.8, 6.0), (1.9, 2.1), (1.9, 2.6)),
    "truck": ((6.5, 10.0), (2.3, 2.6), (3.0, 3.8)),
}


@dataclass
class Vehicle:
    """A vehicle moving at constant speed along its heading, optionally stopping after ``max_travel``."""

    vid: int
    kind: str
    x: float  # ground-level centre of the tight box at t = 0 (world)
    y: float
    yaw: float
    speed: float  # m/s along the heading
    parts: np.ndarray  # (P, 7) boxes in the vehicle frame (x forward, z up from the ground)
    max_travel: float = np.inf  # metres; a queued car stops at the red light
    parked: bool = False

    @property
    def size(self) -> np.ndarray:
        """(l, w, h) of the tight box around all parts."""
        lo, hi = self._extent()
        return hi - lo

    def _extent(self) -> tuple[np.ndarray, np.ndarray]:
        half = self.parts[:, 3:6] / 2
        return (self.parts[:, :3] - half).min(0), (self.parts[:, :3] + half).max(0)

    def state(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, yaw, speed m/s) at time ``t`` seconds."""
        travelled = min(self.speed * t, self.max_travel)
        moving = self.speed > 0 and self.speed * t < self.max_travel
        return (self.x + travelled * np.cos(self.yaw), self.y + travelled * np.sin(self.yaw), self.yaw,
                self.speed if moving else 0.0)

    def world_box(self, t: float) -> np.ndarray:
        """(7,) tight world box around all parts at time ``t``."""
        x, y, yaw, _ = self.state(t)
        lo, hi = self._extent()
        centre = (lo + hi) / 2
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([x + c * centre[0] - s * centre[1], y + s * centre[0] + c * centre[1], centre[2],
                         *(hi - lo), wrap_angle(yaw)])

    def geometry(self, t: float) -> Geometry:
        """The vehicle's parts as world boxes owned by ``vid``."""
        x, y, yaw, _ = self.state(t)
        c, s = np.cos(yaw), np.sin(yaw)
        p = self.parts
        boxes = np.column_stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], p[:, 2],
                                 p[:, 3], p[:, 4], p[:, 5], wrap_angle(np.full(len(p), yaw) + p[:, 6])])
        surfaces = np.array([SURFACE["body"]] + [SURFACE["cabin"]] * (len(p) - 1))
        return Geometry(boxes=boxes, box_owner=np.full(len(p), self.vid), box_surface=surfaces)


def vehicles_geometry(vehicles: list[Vehicle], t: float) -> Geometry:
    """All vehicles' parts at time ``t`` as one :class:`Geometry` (vectorised over parts)."""
    if not vehicles:
        return Geometry()
    parts = np.concatenate([v.parts for v in vehicles])  # (P, 7) vehicle frames
    which = np.repeat(np.arange(len(vehicles)), [len(v.parts) for v in vehicles])
    x, y, yaw, _ = np.array([v.state(t) for v in vehicles]).T[:, which]
    c, s = np.cos(yaw), np.sin(yaw)
    boxes = np.column_stack([x + c * parts[:, 0] - s * parts[:, 1], y + s * parts[:, 0] + c * parts[:, 1],
                             parts[:, 2:6], wrap_angle(yaw + parts[:, 6])])
    first = np.r_[True, which[1:] != which[:-1]]  # the first part of each vehicle is its body
    return Geometry(boxes=boxes, box_owner=np.array([v.vid for v in vehicles])[which],
                    box_surface=np.where(first, SURFACE["body"], SURFACE["cabin"]))


def vehicle_parts(kind: str, length: float, width: float, height: float, rng: np.random.Generator) -> np.ndarray:
    """(2, 7) body + cabin boxes in the vehicle frame whose tight box is length x width x height.

    The body is centred on the vehicle origin; the cabin is narrower and shifted so the
    silhouette looks like a car (cabin behind the bonnet), a van (long cabin) or a truck (cab in front
    of a taller cargo box).
    """
    if kind == "truck":
        cab_len = rng.uniform(2.0, 2.4)
        cargo_len = length - cab_len
        cab_h = height * rng.uniform(0.75, 0.85)
        # The cargo box is the "body" (full height, rear), the cab sits in front.
        return np.array([
            [-length / 2 + cargo_len / 2, 0.0, height / 2, cargo_len, width, height, 0.0],
            [length / 2 - cab_len / 2, 0.0, cab_h / 2, cab_len, width * 0.96, cab_h, 0.0],
        ])
    body_h = height * (rng.uniform(0.50, 0.58) if kind == "car" else rng.uniform(0.45, 0.55))
    cabin_h = height - body_h
    if kind == "car":
        cabin_len = length * rng.uniform(0.45, 0.58)
        cabin_x = -length * rng.uniform(0.04, 0.12)
    else:  # van
        cabin_len = length * rng.uniform(0.70, 0.82)
        cabin_x = -length / 2 + cabin_len / 2 + 0.1
    cabin_w = width * rng.uniform(0.82, 0.9)
    return np.array([
        [0.0, 0.0, body_h / 2, length, width, body_h, 0.0],
        [cabin_x, 0.0, body_h + cabin_h / 2, cabin_len, cabin_w, cabin_h, 0.0],
    ])


def make_vehicle(rng: np.random.Generator, vid: int, kind: str, x: float, y: float, yaw: float,
                 speed: float = 0.0, max_height: float | None = None, parked: bool = False,
                 length: float | None = None) -> Vehicle:
    """A vehicle of random realistic size for its kind, centred (in plan) at (x, y)."""
    (l0, l1), (w0, w1), (h0, h1) = VEHICLE_SIZES[kind]
    length = rng.uniform(l0, l1) if length is None else length
    width = rng.uniform(w0, w1)
    height = rng.uniform(h0, min(h1, max_height) if max_height else h1)
    parts = vehicle_parts(kind, length, width, height, rng)
    return Vehicle(vid=vid, kind=kind, x=x, y=y, yaw=float(wrap_angle(yaw)), speed=speed, parts=parts,
                   parked=parked)


def sample_kind(rng: np.random.Generator, p_van: float = 0.12, p_truck: float = 0.08) -> str:
    """car / van / truck with the given shares."""
    u = rng.random()
    return "van" if u < p_van else "truck" if u < p_van + p_truck else "car"


def sample_length(rng: np.random.Generator, kind: str) -> float:
    (l0, l1), _, _ = VEHICLE_SIZES[kind]
    return float(rng.uniform(l0, l1))


class StaticBuilder:
    """Collects static occluders and turns them into one :class:`Geometry`."""

    def __init__(self):
        self.boxes: list[tuple] = []
        self.box_surface: list[int] = []
        self.cylinders: list[tuple] = []
        self.cyl_surface: list[int] = []
        self.spheroids: list[tuple] = []

    def building(self, x0: float, y0: float, x1: float, y1: float, height: float) -> None:
        """An axis-aligned block covering [x0, x1] x [y0, y1]."""
        self.boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, height / 2, abs(x1 - x0), abs(y1 - y0), height, 0.0))
        self.box_surface.append(SURFACE["building"])

    def wall(self, x0: float, y0: float, x1: float, y1: float, height: float, thickness: float = 0.3) -> None:
        """A thin wall from (x0, y0) to (x1, y1)."""
        length = float(np.hypot(x1 - x0, y1 - y0))
        yaw = float(np.arctan2(y1 - y0, x1 - x0))
        self.boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, height / 2, length, thickness, height, yaw))
        self.box_surface.append(SURFACE["wall"])

    def pole(self, x: float, y: float, height: float, radius: float = 0.12) -> None:
        self.cylinders.append((x, y, 0.0, height, radius))
        self.cyl_surface.append(SURFACE["pole"])

    def tree(self, rng: np.random.Generator, x: float, y: float, scale: float = 1.0) -> None:
        """A trunk cylinder under a spheroid canopy of random size."""
        trunk_h = rng.uniform(1.8, 3.2) * scale
        canopy_rh = rng.uniform(1.5, 2.8) * scale
        canopy_rv = rng.uniform(1.4, 2.4) * scale
        # The canopy starts above ~2.4 m so that it overhangs parked cars without cutting into them.
        canopy_z = max(trunk_h, 2.7) + 0.9 * canopy_rv
        self.cylinders.append((x, y, 0.0, canopy_z - 0.5 * canopy_rv, rng.uniform(0.12, 0.3)))
        self.cyl_surface.append(SURFACE["trunk"])
        self.spheroids.append((x, y, canopy_z, canopy_rh, canopy_rv))

    def geometry(self) -> Geometry:
        return Geometry(
            boxes=np.array(self.boxes).reshape(-1, 7), box_owner=np.full(len(self.boxes), STATIC),
            box_surface=np.array(self.box_surface), cylinders=np.array(self.cylinders).reshape(-1, 5),
            cyl_owner=np.full(len(self.cylinders), STATIC), cyl_surface=np.array(self.cyl_surface),
            spheroids=np.array(self.spheroids).reshape(-1, 5), sph_owner=np.full(len(self.spheroids), STATIC),
            sph_surface=np.full(len(self.spheroids), SURFACE["canopy"]))
