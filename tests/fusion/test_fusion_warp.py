"""Warp: exact whole-cell shifts and 180° turns, a point-raster oracle, empty and partial overlap."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coff.fusion.warp import sender_pixel_coords, warp_batch, warp_to_receiver
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import transform_points

FRONT = BEVGrid(x_range=(0.0, 70.4))  # the paper front crop: x in [0, 70.4], y in [-40, 40] -> map (100, 88), map cell 0.8 m
AROUND = BEVGrid(x_range=(-40.0, 40.0), y_range=(-40.0, 40.0))  # 360° grid -> map (100, 100)


def motion(yaw: float, tx: float, ty: float, tz: float = 0.0) -> np.ndarray:
    """4x4 sender->receiver transform: rotation about z by yaw, then translation."""
    T = np.identity(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (tx, ty, tz)
    return T


def raster(points: np.ndarray, grid: BEVGrid) -> torch.Tensor:
    """(1, H, W) occupancy of map cells containing at least one point."""
    H, W = grid.map_shape
    inside = points[grid.contains(points)]
    cols = np.floor((inside[:, 0] - grid.x_range[0]) / grid.map_cell).astype(int)
    rows = np.floor((inside[:, 1] - grid.y_range[0]) / grid.map_cell).astype(int)
    occ = torch.zeros(1, H, W)
    occ[0, rows, cols] = 1.0
    return occ


@pytest.mark.parametrize("kx, ky", [(5, 0), (0, -7), (3, 4), (-11, 2)])
def test_whole_cell_shift_is_exact(kx, ky):
    torch.manual_seed(0)
    sender = torch.rand(16, *FRONT.map_shape)
    cell = FRONT.map_cell
    # sender origin sits kx, ky map cells ahead/left of the receiver's: receiver cell (i, j) sees
    # sender cell (i - ky, j - kx)
    warped, mask = warp_to_receiver(sender, motion(0.0, kx * cell, ky * cell, tz=0.7), FRONT)
    H, W = FRONT.map_shape
    expected_mask = torch.zeros(H, W, dtype=torch.bool)
    expected = torch.zeros_like(sender)
    rows_r = slice(max(ky, 0), H + min(ky, 0))
    cols_r = slice(max(kx, 0), W + min(kx, 0))
    rows_s = slice(max(-ky, 0), H + min(-ky, 0))
    cols_s = slice(max(-kx, 0), W + min(-kx, 0))
    expected_mask[rows_r, cols_r] = True
    expected[:, rows_r, cols_r] = sender[:, rows_s, cols_s]
    assert torch.equal(mask, expected_mask)
    assert torch.equal(warped, expected)
    assert int(mask.sum()) == (H - abs(ky)) * (W - abs(kx))


def test_half_cell_shift_is_bilinear_average():
    torch.manual_seed(1)
    sender = torch.rand(4, *FRONT.map_shape)
    warped, mask = warp_to_receiver(sender, motion(0.0, -0.5 * FRONT.map_cell, 0.0), FRONT)
    # receiver cell j samples sender column j + 0.5: the mean of columns j and j + 1
    expected = 0.5 * (sender[:, :, :-1] + sender[:, :, 1:])
    assert torch.allclose(warped[:, :, :-1], expected, atol=1e-5)
    assert mask[:, :-1].all() and not mask[:, -1].any()


def test_half_turn_of_360_grid_is_exact():
    torch.manual_seed(2)
    sender = torch.rand(8, *AROUND.map_shape)
    warped, mask = warp_to_receiver(sender, motion(math.pi, 0.0, 0.0), AROUND)
    assert mask.all()
    assert torch.equal(warped, torch.flip(sender, dims=(1, 2)))


def test_quarter_turn_of_square_grid_is_exact():
    torch.manual_seed(3)
    sender = torch.rand(3, *AROUND.map_shape)
    warped, mask = warp_to_receiver(sender, motion(math.pi / 2, 0.0, 0.0), AROUND)
    # receiver point (x, y) = R90 (x_s, y_s) -> x_s = y, y_s = -x: sender[row_s, col_s] with
    # col_s = row_r and row_s = W - 1 - col_r
    expected = torch.flip(sender, dims=(1,)).transpose(1, 2)
    assert mask.all()
    assert torch.equal(warped, expected)


@pytest.mark.parametrize("yaw, tx, ty", [(0.3, 12.0, -5.0), (-2.5, 45.0, 10.0), (1.2, 35.0, -30.0)])
def test_warp_matches_raster_of_transformed_points(yaw, tx, ty):
    """Oracle: rasterise the points after transform_points; IoU with the warped raster >= 0.8."""
    rng = np.random.default_rng(4)
    blobs = []
    for _ in range(30):  # car-sized patches densely filled with points, in the sender frame
        cx, cy = rng.uniform(2, 68), rng.uniform(-38, 38)
        local = rng.uniform([-2.5, -1.5], [2.5, 1.5], size=(1500, 2))
        blobs.append(np.column_stack([local[:, 0] + cx, local[:, 1] + cy, np.zeros(1500), np.ones(1500)]))
    points = np.concatenate(blobs).astype(np.float32)
    T = motion(yaw, tx, ty)
    warped, mask = warp_to_receiver(raster(points, FRONT), T, FRONT)
    oracle = raster(transform_points(points, T), FRONT)[0] > 0
    predicted = warped[0] > 0.5
    # compare inside the overlap (away from its rim, where the sender's blobs are cut)
    inner = mask.clone()
    inner[1:-1, 1:-1] &= mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    inter = (predicted & oracle & inner).sum().item()
    union = ((predicted | oracle) & inner).sum().item()
    assert union > 200, "test scene should put blobs in the overlap"
    assert inter / union >= 0.8
    # nothing the sender did not see appears outside the overlap
    assert not warped[0][~mask].any()


def test_far_sender_has_empty_overlap():
    sender = torch.rand(5, *FRONT.map_shape)
    warped, mask = warp_to_receiver(sender, motion(0.4, 500.0, -300.0), FRONT)
    assert not mask.any()
    assert torch.count_nonzero(warped) == 0


def test_partial_overlap_of_opposite_facing_sender():
    # sender 60 m ahead facing the receiver: the two forward grids overlap on x in [0, 60] of the
    # receiver (sender sees x_s = 60 - x in [0, 70.4])
    _, mask = warp_to_receiver(torch.zeros(1, *FRONT.map_shape), motion(math.pi, 60.0, 0.0), FRONT)
    x, _ = FRONT.cell_centers()
    assert torch.equal(mask, torch.from_numpy(x < 60.0))


def test_mask_matches_pixel_coordinates_and_batch_equals_single():
    torch.manual_seed(5)
    maps = torch.rand(3, 6, *FRONT.map_shape)
    transforms = [motion(0.1, 3.0, 1.0), motion(2.0, 30.0, -20.0), motion(-0.7, 50.0, 25.0)]
    warped, masks = warp_batch(maps, transforms, FRONT)
    for k, T in enumerate(transforms):
        single, single_mask = warp_to_receiver(maps[k], T, FRONT)
        assert torch.equal(single_mask, masks[k])
        assert torch.allclose(single, warped[k])
        col, row = sender_pixel_coords(T, FRONT)
        x_s = FRONT.x_range[0] + (col + 0.5) * FRONT.map_cell
        y_s = FRONT.y_range[0] + (row + 0.5) * FRONT.map_cell
        assert torch.equal(masks[k], torch.from_numpy(FRONT.contains(np.stack([x_s.ravel(), y_s.ravel()], 1))
                                                      .reshape(FRONT.map_shape)))


def test_warp_is_differentiable():
    sender = torch.rand(2, *FRONT.map_shape, requires_grad=True)
    warped, _ = warp_to_receiver(sender, motion(0.2, 5.0, 2.0), FRONT)
    warped.sum().backward()
    assert sender.grad is not None and sender.grad.abs().sum() > 0


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        warp_to_receiver(torch.zeros(2, 10, 10), motion(0, 0, 0), FRONT)
    with pytest.raises(ValueError):
        warp_batch(torch.zeros(2, 1, *FRONT.map_shape), [motion(0, 0, 0)], FRONT)


@pytest.mark.parametrize("yaw, tx, ty", [(0.0, 1.6, -0.8), (math.pi / 2, 4.0, 2.4), (math.pi, -3.2, 0.0)])
def test_splat_equals_the_exact_copy_of_whole_cell_motions(yaw, tx, ty):
    torch.manual_seed(1)
    maps = torch.rand(2, 3, *AROUND.map_shape) * (torch.rand(2, 1, *AROUND.map_shape) < 0.1)
    T = [motion(yaw, tx, ty), motion(yaw, tx, ty)]
    exact, mask = warp_batch(maps, T, AROUND, "nearest")
    splat, splat_mask = warp_batch(maps, T, AROUND, "splat")
    assert torch.equal(mask, splat_mask)
    torch.testing.assert_close(splat, exact, rtol=0, atol=0)


@pytest.mark.parametrize("yaw, tx, ty", [(0.3, 0.37, -1.1), (-2.0, 5.3, 7.9), (1.1, -12.2, 3.3)])
def test_splat_moves_each_cell_to_the_cell_its_centre_lands_in(yaw, tx, ty):
    rng = np.random.default_rng(3)
    H, W = AROUND.map_shape
    T = motion(yaw, tx, ty)
    xs, ys = AROUND.cell_centers()
    for _ in range(5):
        row, col = int(rng.integers(H)), int(rng.integers(W))
        one = torch.zeros(1, 1, H, W)
        one[0, 0, row, col] = 2.5
        warped, mask = warp_batch(one, [T], AROUND, "splat")
        target = transform_points(np.array([[xs[row, col], ys[row, col], 0.0]]), T)[0]
        nonzero = torch.nonzero(warped[0, 0]).tolist()
        if not AROUND.contains(target[None, :2])[0]:
            assert nonzero == []
            continue
        r = int(np.floor((target[1] - AROUND.y_range[0]) / AROUND.map_cell))
        c = int(np.floor((target[0] - AROUND.x_range[0]) / AROUND.map_cell))
        assert nonzero == ([[r, c]] if mask[0, r, c] else [])
        if mask[0, r, c]:
            assert warped[0, 0, r, c].item() == 2.5  # moved, never blended


def test_splat_keeps_a_sparse_map_sharp_where_bilinear_smears_it():
    torch.manual_seed(2)
    maps = torch.rand(1, 4, *AROUND.map_shape) * (torch.rand(1, 1, *AROUND.map_shape) < 0.02)
    T = [motion(0.4, 0.5, -0.3)]
    occupied = lambda m: int((m.amax(dim=1) > 0).sum())
    splat, _ = warp_batch(maps, T, AROUND, "splat")
    bilinear, _ = warp_batch(maps, T, AROUND, "bilinear")
    assert occupied(splat) <= occupied(maps) < occupied(bilinear)
    assert set(splat[splat > 0].tolist()) <= set(maps[maps > 0].tolist())  # values arrive whole, never blended


def test_splat_is_differentiable_with_respect_to_the_map():
    maps = torch.rand(1, 2, *AROUND.map_shape, requires_grad=True)
    warped, _ = warp_batch(maps, [motion(0.7, 3.0, 1.0)], AROUND, "splat")
    warped.sum().backward()
    assert maps.grad is not None and maps.grad.sum() > 0
