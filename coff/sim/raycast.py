"""LiDAR ray casting against triangle meshes with Embree, and the sensor's physics.

The scene is a :class:`World`: one static mesh (terrain, buildings, vegetation, parked cars) whose
Embree BVH is built once, plus the moving meshes (traffic, people) at the frame's time with a
velocity per triangle.  A sweep is cast sector by sector (``LidarModel.sweep_sectors``): each
sector starts its rays where the sensor is when its columns fire, a return from a moving object is
moved by the object's velocity times the sector's time offset (so it lies on the object where it is
then, without rebuilding the BVH per sector), and every point is expressed in the sensor frame of
the moment it was measured -- the motion skew of a real, uncorrected spinning LiDAR (the recorded
pose is the one at the frame's time, when the head faces forward).

Per ray (docs/simulator.md has the figures each is set from):

* rays pass through transmitting surfaces (glass, wire mesh) with the material's probability and
  go on to the next surface; a ray that meets the agent's own body returns nothing (its roof and
  bonnet shadow the lowest beams);
* the return is detected with a probability that falls with the received signal
  ``reflectivity * cos(incidence) / range^2`` around the datasheet's 50 % point
  (``detect_reflectivity`` at ``detect_range``), times the material's specular loss and a small
  random loss (``dropout``);
* range noise grows from ``range_noise`` with the beam footprint on oblique surfaces;
* at depth edges the beam (``beam_divergence_mrad``) straddles two surfaces: some returns land
  between them (mixed pixels), as behind every real car's outline;
* intensity = reflectivity x cos(incidence) (retro-reflectors: x 1), with multiplicative noise.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from coff.sim.lidar import LidarModel
from coff.sim.materials import DROP, REFLECTIVITY, RETRO, TRANSMIT
from coff.sim.mesh import GROUND, PERSON, STATIC, Mesh

MAX_PASSES = 4  # surfaces one ray may pass through (glass in, glass out, a fence) before giving up
EDGE_JUMP = 0.5  # metres between neighbouring returns that mark a depth edge
__all__ = ["MeshScene", "World", "RayGrid", "Scan", "cast_ranges", "cast_scan", "STATIC", "GROUND", "PERSON"]


class MeshScene:
    """One Embree BVH over a mesh: nearest hit of many rays."""

    def __init__(self, mesh: Mesh, velocity: np.ndarray | None = None):
        self.mesh = mesh
        self.normals = mesh.normals()
        self.velocity = np.zeros((mesh.n_faces, 3)) if velocity is None else np.asarray(velocity, dtype=np.float64)
        self._scene = None
        if mesh.n_faces:
            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(self._scene, mesh.triangles().astype(np.float32))

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) distance to the nearest hit (inf: none) and (N,) face index (-1: none)."""
        n = len(origins)
        if self._scene is None or n == 0:
            return np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
        hit = self._scene.run(np.ascontiguousarray(origins, dtype=np.float32),
                              np.ascontiguousarray(directions, dtype=np.float32), output=1)
        face = np.where(hit["geomID"] >= 0, hit["primID"], -1).astype(np.int64)
        return np.where(face >= 0, hit["tfar"].astype(np.float64), np.inf), face


@dataclass
class World:
    """What a LiDAR sees: a static mesh, the moving meshes as a function of time, the reflectivities.

    ``moving(t)`` gives the moving mesh at time ``t`` and each triangle's (F, 3) velocity in m/s.
    """

    static: Mesh
    moving: Callable[[float], tuple[Mesh, np.ndarray]] = field(default=lambda t: (Mesh(), np.zeros((0, 3))))
    reflectivity: np.ndarray = field(default_factory=lambda: REFLECTIVITY.copy())  # per material code
    _static_scene: MeshScene | None = field(default=None, init=False, repr=False)
    _moving_cache: dict = field(default_factory=dict, init=False, repr=False)

    def scenes_at(self, t: float) -> tuple[MeshScene, MeshScene]:
        """(static, moving) BVHs at time ``t`` seconds; the moving one is cached per time."""
        if self._static_scene is None:
            self._static_scene = MeshScene(self.static)
        key = round(float(t), 6)
        if key not in self._moving_cache:
            if len(self._moving_cache) > 64:  # a long run: forget old sweeps
                self._moving_cache.clear()
            self._moving_cache[key] = MeshScene(*self.moving(t))
        return self._static_scene, self._moving_cache[key]


@dataclass
class Scan:
    """One agent's returns: points in its sensor frame, what each hit and its material."""

    points: np.ndarray  # (N, 4) float32 x, y, z, intensity
    owner: np.ndarray  # (N,) int64 vehicle id, STATIC (-1), GROUND (-2) or PERSON (-3)
    surface: np.ndarray  # (N,) int64 material code


class RayGrid:
    """The LiDAR's rays as an (E beams, A columns) grid of unit directions in the sensor frame.

    Beam ``e`` fires at ``elevations[e]`` and its column ``j`` at ``azimuths[j] + azimuth_offset[e]``
    (the per-laser rotational offsets of a real head).  ``fire_time[j]`` is when column ``j`` fires
    relative to the frame's time: the head spins clockwise seen from above and faces +x at the frame
    time (KITTI triggers its camera then).
    """

    def __init__(self, lidar: LidarModel, elevation_offsets_deg: np.ndarray | None = None):
        self.lidar = lidar
        elevations, self.azimuths = lidar.ray_angles()
        if elevation_offsets_deg is not None:  # one unit's calibration residual (domain randomisation)
            elevations = elevations + np.radians(elevation_offsets_deg)
        self.elevations = elevations
        az = self.azimuths[None, :] + np.radians(lidar.beam_azimuth_offsets())[:, None]  # (E, A)
        ce = np.cos(elevations)[:, None]
        self.directions = np.stack([ce * np.cos(az), ce * np.sin(az),
                                    np.broadcast_to(np.sin(elevations)[:, None], az.shape)], axis=-1)
        wrapped = np.angle(np.exp(1j * self.azimuths))
        self.fire_time = -wrapped / (2 * np.pi * lidar.rotation_hz)  # (A,) seconds from the frame time
        edges = np.linspace(-0.5, 0.5, lidar.sweep_sectors + 1) / lidar.rotation_hz
        self.sector = np.clip(np.searchsorted(edges, self.fire_time, side="right") - 1, 0, lidar.sweep_sectors - 1)
        self.sector_time = (edges[:-1] + edges[1:]) / 2
        self.az_step = 2 * np.pi / lidar.n_azimuth

    @property
    def shape(self) -> tuple[int, int]:
        return self.directions.shape[:2]


def _level_yaw(T: np.ndarray) -> float:
    if abs(T[2, 0]) > 1e-6 or abs(T[2, 1]) > 1e-6:
        raise ValueError("cast_scan: the sensor pose must be level (no roll or pitch)")
    return float(np.arctan2(T[1, 0], T[0, 0]))


@dataclass
class _Hits:
    """Per ray of the (E, A) grid: hit point, range, owner, material, cosine of incidence."""

    local: np.ndarray  # (E, A, 3) hit in the sensor frame at the time its column fired
    t: np.ndarray  # (E, A) range along the ray from where it started (inf: nothing)
    owner: np.ndarray
    material: np.ndarray
    cos_incidence: np.ndarray


def _nearest(scenes, origins, directions):
    """Nearest hit over the static and moving BVHs: range, owner, material, cos incidence, velocity."""
    best = np.full(len(origins), np.inf)
    owner = np.full(len(origins), GROUND, dtype=np.int64)
    material = np.zeros(len(origins), dtype=np.int64)
    cos = np.ones(len(origins))
    velocity = np.zeros((len(origins), 3))
    for scene in scenes:
        t, face = scene.intersect(origins, directions)
        closer = t < best
        if closer.any():
            f = face[closer]
            best[closer] = t[closer]
            owner[closer] = scene.mesh.owner[f]
            material[closer] = scene.mesh.material[f]
            cos[closer] = np.abs(np.einsum("ij,ij->i", scene.normals[f], directions[closer]))
            velocity[closer] = scene.velocity[f]
    return best, owner, material, cos, velocity


def _trace(world: World, grid: RayGrid, poses: list[np.ndarray], t0: float, exclude_owner: int | None,
           pass_draws: np.ndarray | None) -> _Hits:
    """Cast every sector of the sweep; rays go on through transmitting surfaces."""
    E, A = grid.shape
    hits = _Hits(np.full((E, A, 3), np.nan), np.full((E, A), np.inf), np.full((E, A), GROUND, dtype=np.int64),
                 np.zeros((E, A), dtype=np.int64), np.ones((E, A)))
    for s, pose in enumerate(poses):
        cols = np.flatnonzero(grid.sector == s)
        if len(cols) == 0:
            continue
        scenes = world.scenes_at(t0)
        d = (grid.directions[:, cols].reshape(-1, 3)) @ pose[:3, :3].T
        origin = np.broadcast_to(pose[:3, 3], d.shape).copy()
        travelled = np.zeros(len(d))
        result = [np.full(len(d), np.inf), np.full(len(d), GROUND, dtype=np.int64), np.zeros(len(d), dtype=np.int64),
                  np.ones(len(d))]
        shift = np.zeros((len(d), 3))
        active = np.arange(len(d))
        for k in range(MAX_PASSES):
            t, own, mat, cos, vel = _nearest(scenes, origin[active], d[active])
            through = np.isfinite(t) & (own != exclude_owner if exclude_owner is not None else True)
            if pass_draws is None:
                through &= TRANSMIT[mat] >= 0.5
            else:
                through &= pass_draws[k][:, cols].reshape(-1)[active] < TRANSMIT[mat]
            through &= k < MAX_PASSES - 1
            stop = ~through
            idx = active[stop]
            result[0][idx] = travelled[idx] + t[stop]
            result[1][idx], result[2][idx], result[3][idx] = own[stop], mat[stop], cos[stop]
            shift[idx] = vel[stop] * grid.sector_time[s]
            go = active[through]
            step = t[through] + 1e-3
            origin[go] += d[go] * step[:, None]
            travelled[go] += step
            active = go
            if len(active) == 0:
                break
        view = (slice(None), cols)
        hits.t[view] = result[0].reshape(E, len(cols))
        hits.owner[view] = result[1].reshape(E, len(cols))
        hits.material[view] = result[2].reshape(E, len(cols))
        hits.cos_incidence[view] = result[3].reshape(E, len(cols))
        with np.errstate(invalid="ignore"):
            world_hit = pose[:3, 3] + d * result[0][:, None] + shift
            # An uncorrected sweep: each return is measured from where the sensor is when it fires.
            hits.local[view] = ((world_hit - pose[:3, 3]) @ pose[:3, :3]).reshape(E, len(cols), 3)
    return hits


def _sweep_poses(grid: RayGrid, pose: np.ndarray, pose_at: Callable[[float], np.ndarray] | None) -> list:
    if pose_at is None:
        return [pose] * grid.lidar.sweep_sectors
    return [np.asarray(pose_at(float(dt)), dtype=np.float64) for dt in grid.sector_time]


def cast_ranges(grid: RayGrid, world: World, T_world_sensor: np.ndarray, exclude_owner: int | None = None,
                t: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free (E, A) range, owner and material of each ray from a still sensor (no sweep motion).

    Rays go through surfaces that transmit at least half the time (glass); a ray that meets
    ``exclude_owner`` gets range inf (it is shadowed, as in :func:`cast_scan`).
    """
    _level_yaw(T_world_sensor)
    hits = _trace(world, grid, [np.asarray(T_world_sensor, dtype=np.float64)] * grid.lidar.sweep_sectors, t,
                  None, None)
    if exclude_owner is not None:
        hits.t[hits.owner == exclude_owner] = np.inf
    return hits.t, hits.owner, hits.material


@dataclass
class _Draws:
    """Every random number of one sweep, drawn for every ray so the draws do not depend on the scene."""

    passes: np.ndarray
    detect: np.ndarray
    range_noise: np.ndarray
    intensity: np.ndarray
    mix: np.ndarray
    mix_at: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, shape) -> "_Draws":
        return cls(rng.random((MAX_PASSES, *shape)), rng.random(shape), rng.standard_normal(shape),
                   rng.standard_normal(shape), rng.random(shape), rng.random(shape))


def _detection_probability(lidar: LidarModel, reflectivity: np.ndarray, hits: _Hits) -> np.ndarray:
    """P(return): a soft threshold on the received signal, times specular and random losses."""
    m = hits.material
    gain = np.where(RETRO[m], 1.0, hits.cos_incidence ** lidar.incidence_exponent)
    with np.errstate(divide="ignore"):
        signal = reflectivity[m] * gain / np.maximum(hits.t, 0.1) ** 2
    threshold = lidar.detect_reflectivity / lidar.detect_range ** 2
    z = np.log(np.maximum(signal, 1e-30) / threshold) / lidar.detect_softness
    return (1.0 - lidar.dropout) * (1.0 - DROP[m]) / (1.0 + np.exp(-np.clip(z, -50, 50)))


def _mixed_pixels(lidar: LidarModel, grid: RayGrid, t: np.ndarray, draws: _Draws) -> np.ndarray:
    """Ranges with some edge returns moved between the two surfaces the beam straddles."""
    out = t.copy()
    share = min(1.0, 1e-3 * lidar.beam_divergence_mrad / grid.az_step) * 0.5
    for shift in (1, -1):
        neighbour = np.roll(t, shift, axis=1)
        with np.errstate(invalid="ignore"):
            edge = np.isfinite(t) & np.isfinite(neighbour) & (t - neighbour > EDGE_JUMP)
        mixed = edge & (draws.mix < share)
        out[mixed] = neighbour[mixed] + draws.mix_at[mixed] * (t[mixed] - neighbour[mixed])
    return out


def cast_scan(grid: RayGrid, world: World, T_world_sensor: np.ndarray, rng: np.random.Generator,
              exclude_owner: int | None = None, noise: bool = True, t: float = 0.0,
              pose_at: Callable[[float], np.ndarray] | None = None) -> Scan:
    """One LiDAR sweep: points in the sensor frame at ``T_world_sensor``, with their labels.

    ``t`` is the frame's time in the world (seconds), ``pose_at(dt)`` the sensor pose ``dt`` seconds
    from it (None: the sensor stands still).  ``noise=False`` turns off every random effect: rays go
    through glass, every hit returns, no noise, no mixed pixels.
    """
    lidar = grid.lidar
    _level_yaw(T_world_sensor)
    pose = np.asarray(T_world_sensor, dtype=np.float64)
    draws = _Draws.draw(rng, grid.shape) if noise else None
    hits = _trace(world, grid, _sweep_poses(grid, pose, pose_at), t, exclude_owner,
                  None if draws is None else draws.passes)
    valid = np.isfinite(hits.t)
    if exclude_owner is not None:  # the agent's own body shadows the rays that meet it
        valid &= hits.owner != exclude_owner
    local = hits.local
    r = np.linalg.norm(local, axis=-1)
    intensity = world.reflectivity[hits.material] * np.where(RETRO[hits.material], 1.0,
                                                              hits.cos_incidence ** lidar.incidence_exponent)
    if draws is not None:
        valid &= draws.detect < _detection_probability(lidar, world.reflectivity, hits)
        # The footprint of a divergent beam spans depths on an oblique surface.
        tan = np.sqrt(np.maximum(1 - hits.cos_incidence ** 2, 0)) / np.maximum(hits.cos_incidence, 0.1)
        footprint = 0.5e-3 * lidar.beam_divergence_mrad * np.where(np.isfinite(r), r, 0) * tan
        noisy = _mixed_pixels(lidar, grid, np.where(valid, r, np.nan), draws)
        noisy = noisy + draws.range_noise * np.hypot(lidar.range_noise, footprint)
        scale = np.divide(noisy, r, out=np.ones_like(r), where=valid & (r > 0))
        local = local * scale[..., None]
        r = np.where(valid, noisy, r)
        intensity = intensity * np.exp(lidar.intensity_noise * draws.intensity)
    valid &= (r >= lidar.min_range) & (r <= lidar.max_range)
    points = np.column_stack([local[valid], np.clip(intensity[valid], 0.0, 1.0)])
    return Scan(points=points.astype(np.float32), owner=hits.owner[valid], surface=hits.material[valid])
