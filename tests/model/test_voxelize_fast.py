"""The voxeliser's single gather of the kept points and the pillar net's in-place scatter give the same
pillars and the same pseudo-image as before, bit for bit (issue #27).  ``_reference_*`` is the code before
the change, kept as the oracle."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from coff.geometry.grid import BEVGrid
from coff.model.encoder import PillarEncoder
from coff.model.voxelize import PillarVoxelizer, _polar

GRID = BEVGrid(x_range=(-12.8, 12.8), y_range=(-6.4, 6.4), z_range=(-3.0, 1.0), cell=0.4, stride=2)


def _reference_voxelize(vox: PillarVoxelizer, points_list):
    g = vox.grid
    device = points_list[0].device if points_list else torch.device("cpu")
    batch_size = len(points_list)
    points = torch.cat([p.reshape(-1, 4).float() for p in points_list]) if points_list else torch.zeros(0, 4)
    batch = torch.repeat_interleave(torch.arange(batch_size, device=device),
                                    torch.tensor([len(p) for p in points_list], device=device, dtype=torch.long))
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    inside = ((x >= g.x_range[0]) & (x < g.x_range[1]) & (y >= g.y_range[0]) & (y < g.y_range[1])
              & (z >= g.z_range[0]) & (z < g.z_range[1]) & torch.isfinite(points).all(dim=1))
    points, batch = points[inside], batch[inside]
    col = ((points[:, 0] - g.x_range[0]) / g.cell).floor().long().clamp_(0, g.nx - 1)
    row = ((points[:, 1] - g.y_range[0]) / g.cell).floor().long().clamp_(0, g.ny - 1)
    flat = batch * (g.ny * g.nx) + row * g.nx + col
    order = torch.argsort(flat, stable=True)
    points, flat, col, row = points[order], flat[order], col[order], row[order]
    pillar_cell, pillar_of_point, counts = torch.unique_consecutive(flat, return_inverse=True, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank_in_pillar = torch.arange(len(flat), device=device) - starts[pillar_of_point]
    keep = rank_in_pillar < vox.max_points
    points, flat, col, row, pillar_of_point = (points[keep], flat[keep], col[keep], row[keep], pillar_of_point[keep])
    kept = counts.clamp(max=vox.max_points)
    xyz_sum = torch.zeros(len(counts), 3, device=device).index_add_(0, pillar_of_point, points[:, :3])
    pillar_mean = xyz_sum / kept.unsqueeze(1).float()
    centre_x = g.x_range[0] + (col.float() + 0.5) * g.cell
    centre_y = g.y_range[0] + (row.float() + 0.5) * g.cell
    to_mean = points[:, :3] - pillar_mean[pillar_of_point]
    to_centre = torch.stack([points[:, 0] - centre_x, points[:, 1] - centre_y], dim=1)
    position = points[:, :2]
    if vox.point_axes == "polar":
        position, to_mean_xy, to_centre = _polar(points[:, :2], position, to_mean[:, :2], to_centre)
        to_mean = torch.cat([to_mean_xy, to_mean[:, 2:]], dim=1)
    if not vox.absolute_xy:
        position = torch.zeros_like(position)
    features = torch.cat([position, points[:, 2:4], to_mean, to_centre], dim=1)
    occupied = torch.zeros(batch_size * g.ny * g.nx, dtype=torch.bool, device=device)
    occupied[pillar_cell] = True
    return features, kept, pillar_cell, occupied.view(batch_size, g.ny, g.nx)


def _reference_encode(enc: PillarEncoder, pillars):
    g, C, B = enc.grid, enc.out_channels, pillars.batch_size
    x = enc.linear(pillars.features)
    use_batch_stats = enc.training and x.shape[0] > 1
    x = F.relu(F.batch_norm(x, enc.norm.running_mean, enc.norm.running_var, enc.norm.weight, enc.norm.bias,
                            use_batch_stats, enc.norm.momentum, enc.norm.eps))
    pillar_features = torch.segment_reduce(x, "max", lengths=pillars.points_per_pillar)
    canvas = torch.zeros(B * g.ny * g.nx, C, dtype=x.dtype)
    canvas = canvas.index_put((pillars.pillar_cell,), pillar_features)
    return canvas.view(B, g.ny, g.nx, C).permute(0, 3, 1, 2)


def cloud(seed: int, n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(n, 4, generator=g) * torch.tensor([30.0, 16.0, 5.0, 1.0]) - torch.tensor([15.0, 8.0, 3.5, 0.0])
    pts[: n // 3, :2] = torch.round(pts[: n // 3, :2] * 2) / 2  # piles in few pillars: more than max_points each
    pts[n // 3: n // 3 + 5] = float("nan")
    pts[-3:, 0] = 12.8  # on the upper edge: outside
    return pts


def bits_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    if a.dtype == torch.float32:
        return a.shape == b.shape and torch.equal(a.view(torch.int32), b.view(torch.int32))
    return a.dtype == b.dtype and torch.equal(a, b)


@pytest.mark.parametrize("point_axes", ["sensor", "polar"])
@pytest.mark.parametrize("absolute_xy", [True, False])
@pytest.mark.parametrize("max_points", [32, 3])
def test_pillars_and_pseudo_image_unchanged(point_axes, absolute_xy, max_points):
    vox = PillarVoxelizer(GRID, max_points, absolute_xy, point_axes)
    torch.manual_seed(0)
    enc = PillarEncoder(GRID, 16).eval()
    for batch in ([cloud(1, 3000)], [cloud(2, 500), torch.zeros(0, 4), cloud(3, 4000)]):
        pillars = vox(batch)
        features, kept, cells, occupied = _reference_voxelize(vox, batch)
        assert bits_equal(pillars.features, features)
        assert torch.equal(pillars.points_per_pillar, kept) and torch.equal(pillars.pillar_cell, cells)
        assert torch.equal(pillars.occupied, occupied)
        with torch.inference_mode():
            assert bits_equal(enc(pillars), _reference_encode(enc, pillars))


def test_in_place_scatter_keeps_the_gradient():
    vox = PillarVoxelizer(GRID, 8)
    torch.manual_seed(1)
    enc = PillarEncoder(GRID, 8).train()
    pillars = vox([cloud(4, 2000)])
    image = enc(pillars)
    assert bits_equal(image.detach(), _reference_encode(enc, pillars).detach())
    image.square().sum().backward()
    assert enc.linear.weight.grad is not None and enc.linear.weight.grad.abs().sum() > 0
