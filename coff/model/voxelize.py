"""Pure-torch pillar voxeliser (PointPillars): points -> per-point pillar features + cell ids.

No python loop over pillars: points are sorted by their flattened cell index, runs of equal
indices are pillars, and a point's rank inside its run decides whether it is kept (first N in
input order, so the result is deterministic).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from coff.geometry.grid import BEVGrid

PILLAR_FEATURES = 9  # x, y, z, i, offsets to pillar mean (3), offsets to pillar centre (2)
POINT_AXES = ("sensor", "polar")  # the axes the x, y features are written in (ModelConfig.point_axes)


@dataclass
class Pillars:
    """Kept points of a batch with their decorated features and flattened canvas cell."""

    features: Tensor  # (P, 9) float32, points grouped by pillar (sorted by cell)
    points_per_pillar: Tensor  # (n_pillars,) int64 kept points of each pillar, in that order
    pillar_cell: Tensor  # (n_pillars,) int64 flattened canvas cell: b * ny * nx + row * nx + col
    occupied: Tensor  # (B, ny, nx) bool, True where a pillar holds >= 1 point
    batch_size: int


def _polar(xy: Tensor, *vectors: Tensor) -> tuple[Tensor, ...]:
    """Each (P, 2) vector in the basis (r, t) of its point: r along the range direction, t 90 deg left of it."""
    r = torch.linalg.vector_norm(xy, dim=1, keepdim=True).clamp_min(1e-6)
    radial = xy / r
    tangential = torch.stack([-radial[:, 1], radial[:, 0]], dim=1)
    return tuple(torch.stack([(v * radial).sum(1), (v * tangential).sum(1)], dim=1) for v in vectors)


class PillarVoxelizer:
    """Crop points to the grid range and decorate them as PointPillars does."""

    def __init__(self, grid: BEVGrid, max_points_per_pillar: int = 32, absolute_xy: bool = True,
                 point_axes: str = "sensor"):
        if point_axes not in POINT_AXES:
            raise ValueError(f"point_axes must be one of {POINT_AXES}, got {point_axes!r}")
        self.grid = grid
        self.max_points = int(max_points_per_pillar)
        # False: x, y enter only as offsets, so a pillar's features do not say where the sensor was.
        self.absolute_xy = absolute_xy
        # "polar": every xy vector (position, offsets) is written along the point's own range direction and
        # across it, so the features do not depend on where the sensor's x axis points; a map the warp
        # turns then carries what a sensor turned the same way would have encoded (up to the pillars)
        self.point_axes = point_axes

    def __call__(self, points_list: list[Tensor]) -> Pillars:
        """``points_list``: B tensors (N_b, 4) in the sensor frame, all on one device."""
        g = self.grid
        device = points_list[0].device if points_list else torch.device("cpu")
        batch_size = len(points_list)
        points = torch.cat([p.reshape(-1, 4).float() for p in points_list]) if points_list else torch.zeros(0, 4)
        batch = torch.repeat_interleave(
            torch.arange(batch_size, device=device),
            torch.tensor([len(p) for p in points_list], device=device, dtype=torch.long))

        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        inside = ((x >= g.x_range[0]) & (x < g.x_range[1]) & (y >= g.y_range[0]) & (y < g.y_range[1])
                  & (z >= g.z_range[0]) & (z < g.z_range[1]) & torch.isfinite(points).all(dim=1))
        points, batch = points[inside], batch[inside]

        # Clamp guards the float edge case where (x - x_min) / cell rounds up to nx.
        col = ((points[:, 0] - g.x_range[0]) / g.cell).floor().long().clamp_(0, g.nx - 1)
        row = ((points[:, 1] - g.y_range[0]) / g.cell).floor().long().clamp_(0, g.ny - 1)
        flat = batch * (g.ny * g.nx) + row * g.nx + col

        order = torch.argsort(flat, stable=True)
        pillar_cell, pillar_of_point, counts = torch.unique_consecutive(
            flat[order], return_inverse=True, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        rank_in_pillar = torch.arange(len(order), device=device) - starts[pillar_of_point]
        keep = rank_in_pillar < self.max_points
        # one gather per array of the kept points in pillar order (instead of sorting them all, then keeping)
        kept_points = order[keep]
        points, col, row, pillar_of_point = (
            points[kept_points], col[kept_points], row[kept_points], pillar_of_point[keep])

        kept = counts.clamp(max=self.max_points)  # (n_pillars,)
        kept_counts = kept.unsqueeze(1).float()
        xyz_sum = torch.zeros(len(counts), 3, device=device).index_add_(0, pillar_of_point, points[:, :3])
        pillar_mean = xyz_sum / kept_counts  # (n_pillars, 3)
        centre_x = g.x_range[0] + (col.float() + 0.5) * g.cell
        centre_y = g.y_range[0] + (row.float() + 0.5) * g.cell
        to_mean = points[:, :3] - pillar_mean[pillar_of_point]
        to_centre = torch.stack([points[:, 0] - centre_x, points[:, 1] - centre_y], dim=1)
        position = points[:, :2]
        if self.point_axes == "polar":
            position, to_mean_xy, to_centre = _polar(points[:, :2], position, to_mean[:, :2], to_centre)
            to_mean = torch.cat([to_mean_xy, to_mean[:, 2:]], dim=1)
        if not self.absolute_xy:
            position = torch.zeros_like(position)
        features = torch.cat([
            position, points[:, 2:4],                            # x, y (or range, 0; or 0, 0), z, i
            to_mean,                                             # offsets to the pillar mean
            to_centre,                                           # offsets to the pillar centre
        ], dim=1)  # (P, 9)

        occupied = torch.zeros(batch_size * g.ny * g.nx, dtype=torch.bool, device=device)
        occupied[pillar_cell] = True
        return Pillars(features, kept, pillar_cell, occupied.view(batch_size, g.ny, g.nx), batch_size)
