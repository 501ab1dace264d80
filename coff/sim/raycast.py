"""Vectorised LiDAR ray casting against a ground plane, boxes, vertical cylinders and spheroids.

Every primitive is culled to the block of rays (elevation x azimuth) that can reach it, so a scan
costs roughly the number of rays that actually land on objects.  True occlusion is the nearest
hit along each ray.  The ground is the plane z = 0 of the world frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coff.sim.lidar import LidarModel

# Surface types and their mean reflectivity (intensity in [0, 1]); index = surface code.
SURFACES = ("ground", "body", "cabin", "building", "wall", "trunk", "canopy", "pole")
SURFACE_INTENSITY = np.array([0.10, 0.55, 0.25, 0.40, 0.35, 0.30, 0.18, 0.65])
SURFACE = {name: i for i, name in enumerate(SURFACES)}
STATIC = -1  # owner id of anything that is not a vehicle
NO_HIT = -2  # owner id of the ground


def _empty(cols: int) -> np.ndarray:
    return np.zeros((0, cols), dtype=np.float64)


def _ints() -> np.ndarray:
    return np.zeros(0, dtype=np.int64)


@dataclass
class Geometry:
    """World-frame primitives, each with an owner id (vehicle id or -1) and a surface code."""

    boxes: np.ndarray = field(default_factory=lambda: _empty(7))  # (Nb, 7) x,y,z,l,w,h,yaw
    box_owner: np.ndarray = field(default_factory=_ints)
    box_surface: np.ndarray = field(default_factory=_ints)
    cylinders: np.ndarray = field(default_factory=lambda: _empty(5))  # (Nc, 5) cx,cy,z0,z1,r
    cyl_owner: np.ndarray = field(default_factory=_ints)
    cyl_surface: np.ndarray = field(default_factory=_ints)
    spheroids: np.ndarray = field(default_factory=lambda: _empty(5))  # (Ns, 5) cx,cy,cz,r_h,r_v
    sph_owner: np.ndarray = field(default_factory=_ints)
    sph_surface: np.ndarray = field(default_factory=_ints)

    def __post_init__(self):
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7)
        self.cylinders = np.asarray(self.cylinders, dtype=np.float64).reshape(-1, 5)
        self.spheroids = np.asarray(self.spheroids, dtype=np.float64).reshape(-1, 5)
        for name in ("box_owner", "box_surface", "cyl_owner", "cyl_surface", "sph_owner", "sph_surface"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.int64).reshape(-1))
        if not (len(self.boxes) == len(self.box_owner) == len(self.box_surface)
                and len(self.cylinders) == len(self.cyl_owner) == len(self.cyl_surface)
                and len(self.spheroids) == len(self.sph_owner) == len(self.sph_surface)):
            raise ValueError("Geometry: every primitive needs one owner and one surface")

    @staticmethod
    def concat(parts: list["Geometry"]) -> "Geometry":
        """Join several geometries into one."""
        if not parts:
            return Geometry()
        return Geometry(**{name: np.concatenate([getattr(p, name) for p in parts])
                           for name in Geometry.__dataclass_fields__})


@dataclass
class Scan:
    """One agent's returns: points in its sensor frame, what each hit and how far it was."""

    points: np.ndarray  # (N, 4) float32 x, y, z, intensity
    owner: np.ndarray  # (N,) int64 vehicle id, STATIC (-1) or NO_HIT (-2) for the ground
    surface: np.ndarray  # (N,) int64 surface code


def _upright_frame(T_world_sensor: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(xy translation, height, yaw) of a sensor pose; the simulator only casts level sensors."""
    T = np.asarray(T_world_sensor, dtype=np.float64)
    if abs(T[2, 0]) > 1e-6 or abs(T[2, 1]) > 1e-6:
        raise ValueError("cast_scan: the sensor pose must be level (no roll or pitch)")
    return T[:2, 3], float(T[2, 3]), float(np.arctan2(T[1, 0], T[0, 0]))


def _to_sensor_xy(xy: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - origin
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


class RayGrid:
    """The LiDAR's ray directions as (E, A) component arrays, plus the ground hit of each ray."""

    def __init__(self, lidar: LidarModel):
        self.lidar = lidar
        self.elevations, self.azimuths = lidar.ray_angles()
        ce, se = np.cos(self.elevations)[:, None], np.sin(self.elevations)[:, None]
        self.dx = ce * np.cos(self.azimuths)[None]  # (E, A)
        self.dy = ce * np.sin(self.azimuths)[None]
        self.dz = np.broadcast_to(se, self.dx.shape).copy()
        # No exactly-zero component: the slab test would compute 0 * inf on a face through the origin.
        for d in (self.dx, self.dy, self.dz):
            d[np.abs(d) < 1e-12] = 1e-12
        self.az_step = 2 * np.pi / lidar.n_azimuth

    def ground_range(self, height: float) -> np.ndarray:
        """(E, A) distance to the plane ``height`` below the sensor (inf for rays going up)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(self.dz < 0, -height / self.dz, np.inf)
        return t

    def azimuth_columns(self, centre_az: np.ndarray, half_width: np.ndarray) -> list[np.ndarray]:
        """Column indices (mod A) covering each interval [centre - half, centre + half]."""
        lo = np.ceil((centre_az - half_width) / self.az_step).astype(np.int64)
        hi = np.floor((centre_az + half_width) / self.az_step).astype(np.int64)
        A = self.lidar.n_azimuth
        return [np.arange(a, b + 1) % A if b - a + 1 < A else np.arange(A) for a, b in zip(lo, hi)]

    def elevation_rows(self, lo: np.ndarray, hi: np.ndarray) -> list[slice]:
        """Row slices of the beams whose elevation lies in each [lo, hi]."""
        a = np.searchsorted(self.elevations, lo, side="left")
        b = np.searchsorted(self.elevations, hi, side="right")
        return [slice(int(i), int(j)) for i, j in zip(a, b)]


def _angular_blocks(grid: RayGrid, centre_xy: np.ndarray, radius: np.ndarray, z_lo: np.ndarray,
                    z_hi: np.ndarray, max_range: float):
    """Yield (index, rows, cols) of the ray block that can reach each primitive's bounding cylinder."""
    dist = np.hypot(centre_xy[:, 0], centre_xy[:, 1])
    inside = dist <= radius + 1e-3
    near = np.maximum(dist - radius, 1e-3)
    far = dist + radius
    centre_az = np.arctan2(centre_xy[:, 1], centre_xy[:, 0])
    half = np.where(inside, np.pi, np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0, 1)))
    # A bottom below the sensor is steepest from the nearest point, a top above it likewise.
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, near, far))
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, near, far))
    el_lo = np.where(inside & (z_lo < 0), -np.pi / 2, el_lo)
    el_hi = np.where(inside & (z_hi > 0), np.pi / 2, el_hi)
    reachable = np.flatnonzero(near < max_range)
    if len(reachable) == 0:
        return
    cols = grid.azimuth_columns(centre_az[reachable], half[reachable])
    rows = grid.elevation_rows(el_lo[reachable], el_hi[reachable])
    for k, i in enumerate(reachable):
        if rows[k].stop > rows[k].start and len(cols[k]):
            yield i, rows[k], cols[k]


def _box_range(dx, dy, dz, centre, size, yaw) -> np.ndarray:
    """Entry distance of rays from the origin into one oriented box (inf where missed).

    Callers silence numpy's divide/invalid warnings (rays parallel to a face give inf / nan).
    """
    c, s = np.cos(yaw), np.sin(yaw)
    # Ray origin and directions in the box's own frame.
    ox, oy, oz = -(c * centre[0] + s * centre[1]), -(-s * centre[0] + c * centre[1]), -centre[2]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    half = size / 2
    t_near = t_far = None
    for o, d, h in ((ox, lx, half[0]), (oy, ly, half[1]), (oz, dz, half[2])):
        inv = 1.0 / d
        t1, t2 = (-h - o) * inv, (h - o) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = lo if t_near is None else np.maximum(t_near, lo)
        t_far = hi if t_far is None else np.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def _quadratic_entry(a, b, c) -> np.ndarray:
    """Smallest positive root of a t^2 + b t + c = 0 where the origin is outside (c > 0)."""
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(disc)) / (2 * a)  # nan where disc < 0: masked below
    ok = (disc >= 0) & (a > 0) & (c > 0) & (t > 0)
    return np.where(ok, t, np.inf)


def _cylinder_range(dx, dy, dz, cx, cy, z0, z1, r) -> np.ndarray:
    """Entry distance into a vertical cylinder's side wall (its caps are never seen from a car)."""
    a = dx * dx + dy * dy
    b = -2 * (cx * dx + cy * dy)
    c = cx * cx + cy * cy - r * r
    t = _quadratic_entry(a, b, c)
    z = t * dz
    return np.where((z >= z0) & (z <= z1), t, np.inf)


def _spheroid_range(dx, dy, dz, cx, cy, cz, rh, rv) -> np.ndarray:
    """Entry distance into an upright spheroid (circular in plan, radius rh; half height rv)."""
    ux, uy, uz = dx / rh, dy / rh, dz / rv
    px, py, pz = -cx / rh, -cy / rh, -cz / rv
    a = ux * ux + uy * uy + uz * uz
    b = 2 * (px * ux + py * uy + pz * uz)
    c = px * px + py * py + pz * pz - 1.0
    return _quadratic_entry(a, b, c)


def _sensor_frame_primitives(geometry: Geometry, origin: np.ndarray, height: float, yaw: float):
    """Yield (kind, sensor-frame parameters, bounding centre xy, radius, z_lo, z_hi, owner, surface)."""
    g = geometry
    centre = np.column_stack([_to_sensor_xy(g.boxes[:, :2], origin, yaw), g.boxes[:, 2] - height])
    params = np.column_stack([centre, g.boxes[:, 3:6], g.boxes[:, 6] - yaw])
    yield ("box", params, centre[:, :2], 0.5 * np.hypot(g.boxes[:, 3], g.boxes[:, 4]),
           centre[:, 2] - g.boxes[:, 5] / 2, centre[:, 2] + g.boxes[:, 5] / 2, g.box_owner, g.box_surface)
    xy = _to_sensor_xy(g.cylinders[:, :2], origin, yaw)
    z0, z1 = g.cylinders[:, 2] - height, g.cylinders[:, 3] - height
    yield ("cylinder", np.column_stack([xy, z0, z1, g.cylinders[:, 4]]), xy, g.cylinders[:, 4], z0, z1,
           g.cyl_owner, g.cyl_surface)
    xy = _to_sensor_xy(g.spheroids[:, :2], origin, yaw)
    cz = g.spheroids[:, 2] - height
    yield ("spheroid", np.column_stack([xy, cz, g.spheroids[:, 3:5]]), xy, g.spheroids[:, 3],
           cz - g.spheroids[:, 4], cz + g.spheroids[:, 4], g.sph_owner, g.sph_surface)


def _primitive_range(kind: str, dx, dy, dz, p: np.ndarray) -> np.ndarray:
    if kind == "box":
        return _box_range(dx, dy, dz, p[:3], p[3:6], p[6])
    if kind == "cylinder":
        return _cylinder_range(dx, dy, dz, *p)
    return _spheroid_range(dx, dy, dz, *p)


def cast_ranges(grid: RayGrid, geometry: Geometry, T_world_sensor: np.ndarray,
                exclude_owner: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free nearest hit per ray: (E, A) range, owner id and surface code."""
    origin, height, yaw = _upright_frame(T_world_sensor)
    best = grid.ground_range(height)
    # One label per ray (0 = ground, k = k-th primitive) keeps the inner loop to one extra array.
    label = np.zeros(best.shape, dtype=np.int64)
    owners, surfaces = [np.array([NO_HIT])], [np.array([SURFACE["ground"]])]
    n_labels = 1
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for kind, params, xy, radius, z_lo, z_hi, own, surf in _sensor_frame_primitives(geometry, origin, height,
                                                                                         yaw):
            keep = np.ones(len(own), bool) if exclude_owner is None else own != exclude_owner
            index = np.flatnonzero(keep)
            for i, rows, cols in _angular_blocks(grid, xy[index], radius[index], z_lo[index], z_hi[index],
                                                 grid.lidar.max_range):
                view = (rows, cols)
                t = _primitive_range(kind, grid.dx[view], grid.dy[view], grid.dz[view], params[index[i]])
                current = best[view]
                closer = t < current
                if closer.any():
                    best[view] = np.where(closer, t, current)
                    label[view] = np.where(closer, n_labels + i, label[view])
            owners.append(own[index])
            surfaces.append(surf[index])
            n_labels += len(index)
    return best, np.concatenate(owners)[label], np.concatenate(surfaces)[label]


def cast_scan(grid: RayGrid, geometry: Geometry, T_world_sensor: np.ndarray, rng: np.random.Generator,
              exclude_owner: int | None = None, noise: bool = True) -> Scan:
    """One LiDAR sweep from a level sensor pose: noisy points in the sensor frame and their labels."""
    lidar = grid.lidar
    best, owner, surface = cast_ranges(grid, geometry, T_world_sensor, exclude_owner)
    valid = (best >= lidar.min_range) & (best <= lidar.max_range)
    # Noise is drawn for every ray (not only the hits) so the draws do not depend on the scene.
    range_noise = rng.normal(0.0, lidar.range_noise, best.shape) if noise else np.zeros(best.shape)
    intensity_noise = rng.normal(0.0, lidar.intensity_noise, best.shape) if noise else np.zeros(best.shape)
    dropped = rng.random(best.shape) < lidar.dropout if noise else np.zeros(best.shape, bool)
    valid &= ~dropped
    t = best[valid] + range_noise[valid]
    intensity = np.clip(SURFACE_INTENSITY[surface[valid]] + intensity_noise[valid], 0.0, 1.0)
    points = np.column_stack([grid.dx[valid] * t, grid.dy[valid] * t, grid.dz[valid] * t, intensity])
    return Scan(points=points.astype(np.float32), owner=owner[valid], surface=surface[valid])
